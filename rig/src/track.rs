//! A reference read from a time-stamped CSV file (`[reference] kind = "csv"`), interpolated
//! smoothly with analytic derivatives.
//!
//! Columns, by header name: `t_s,x_m,y_m,z_m` (required), `vx_m_s,vy_m_s,vz_m_s` and
//! `ax_m_s2,ay_m_s2,az_m_s2` (optional, each group whole), `yaw_rad` (optional). Between two
//! rows the position is a polynomial matching what the file gives at both ends:
//!
//! - positions only: a natural cubic spline (continuous to the acceleration);
//! - with velocities: cubic Hermite (continuous velocity, the file's at every row);
//! - with velocities and accelerations: quintic Hermite (continuous acceleration, the file's
//!   at every row).
//!
//! The yaw is interpolated linearly on its unwrapped angle. Before the first row the track
//! rests at it, after the last at the last. A bad file is refused naming its line and column.

use std::path::Path;

use nalgebra::{DMatrix, DVector};

/// The track: per row time, and per interval one polynomial per axis in `τ ∈ [0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct Track {
    t: Vec<f64>,
    /// `coeffs[i][axis]`: 6 coefficients (quintic; lower orders padded with zeros).
    coeffs: Vec<[[f64; 6]; 3]>,
    /// Unwrapped yaw per row, if the file has it.
    yaw: Option<Vec<f64>>,
}

/// The columns of one row.
struct Row {
    t: f64,
    p: [f64; 3],
    v: Option<[f64; 3]>,
    a: Option<[f64; 3]>,
    yaw: Option<f64>,
}

/// Quintic Hermite basis on [0, 1] with end values, slopes and curvatures (in τ units).
fn hermite5(p0: f64, v0: f64, a0: f64, p1: f64, v1: f64, a1: f64) -> [f64; 6] {
    let c0 = p0;
    let c1 = v0;
    let c2 = a0 / 2.0;
    // solve for c3, c4, c5 from the end conditions
    let d0 = p1 - (c0 + c1 + c2);
    let d1 = v1 - (c1 + 2.0 * c2);
    let d2 = a1 - 2.0 * c2;
    let c3 = 10.0 * d0 - 4.0 * d1 + 0.5 * d2;
    let c4 = -15.0 * d0 + 7.0 * d1 - d2;
    let c5 = 6.0 * d0 - 3.0 * d1 + 0.5 * d2;
    [c0, c1, c2, c3, c4, c5]
}

impl Track {
    /// Reads `path`. Errors name the line (1 = the header) and the column.
    pub fn from_file(path: &Path) -> Result<Self, String> {
        let text =
            std::fs::read_to_string(path).map_err(|e| format!("cannot read the file ({e})"))?;
        Self::from_csv(&text)
    }

    /// Parses CSV text (see the module docs).
    pub fn from_csv(text: &str) -> Result<Self, String> {
        let mut reader = csv::ReaderBuilder::new()
            .trim(csv::Trim::All)
            .comment(Some(b'#'))
            .from_reader(text.as_bytes());
        let header = reader
            .headers()
            .map_err(|e| format!("line 1: {e}"))?
            .clone();
        let col = |name: &str| header.iter().position(|h| h == name);
        let need = |name: &str| {
            col(name)
                .ok_or_else(|| format!("line 1: no column `{name}` (required: t_s, x_m, y_m, z_m)"))
        };
        let (ct, cx, cy, cz) = (need("t_s")?, need("x_m")?, need("y_m")?, need("z_m")?);
        let group = |names: [&str; 3]| -> Result<Option<[usize; 3]>, String> {
            match names.map(col) {
                [Some(a), Some(b), Some(c)] => Ok(Some([a, b, c])),
                [None, None, None] => Ok(None),
                _ => Err(format!(
                    "line 1: columns {names:?} come together (all three or none)"
                )),
            }
        };
        let cv = group(["vx_m_s", "vy_m_s", "vz_m_s"])?;
        let ca = group(["ax_m_s2", "ay_m_s2", "az_m_s2"])?;
        if ca.is_some() && cv.is_none() {
            return Err("line 1: accelerations need the velocity columns too".into());
        }
        let cyaw = col("yaw_rad");
        let mut rows: Vec<Row> = Vec::new();
        for rec in reader.records() {
            let rec = rec.map_err(|e| {
                let line = e.position().map_or(0, csv::Position::line);
                format!("line {line}: {e}")
            })?;
            let line = rec.position().map_or(0, csv::Position::line);
            let num = |c: usize| -> Result<f64, String> {
                let name = &header[c];
                let v: f64 = rec
                    .get(c)
                    .ok_or_else(|| format!("line {line}, column {name}: missing"))?
                    .parse()
                    .map_err(|e| format!("line {line}, column {name}: not a number ({e})"))?;
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(format!("line {line}, column {name}: not finite ({v})"))
                }
            };
            let three = |c: [usize; 3]| -> Result<[f64; 3], String> {
                Ok([num(c[0])?, num(c[1])?, num(c[2])?])
            };
            let row = Row {
                t: num(ct)?,
                p: three([cx, cy, cz])?,
                v: cv.map(three).transpose()?,
                a: ca.map(three).transpose()?,
                yaw: cyaw.map(num).transpose()?,
            };
            if row.p[2] < 0.0 {
                return Err(format!(
                    "line {line}, column z_m: below the ground ({})",
                    row.p[2]
                ));
            }
            if let Some(prev) = rows.last()
                && row.t <= prev.t
            {
                return Err(format!(
                    "line {line}, column t_s: {} does not come after {} (times must increase)",
                    row.t, prev.t
                ));
            }
            if rows.is_empty() && row.t < 0.0 {
                return Err(format!("line {line}, column t_s: {} is before 0", row.t));
            }
            rows.push(row);
        }
        if rows.len() < 2 {
            return Err(format!(
                "{} data row(s): at least two are needed",
                rows.len()
            ));
        }
        Ok(Self::build(&rows))
    }

    fn build(rows: &[Row]) -> Self {
        let n = rows.len() - 1;
        let h: Vec<f64> = rows.windows(2).map(|w| w[1].t - w[0].t).collect();
        let mut coeffs = vec![[[0.0; 6]; 3]; n];
        for axis in 0..3 {
            // slopes and curvatures (in seconds) at each row
            let (v, a): (Vec<f64>, Vec<f64>) = match (rows[0].v, rows[0].a) {
                (Some(_), Some(_)) => rows
                    .iter()
                    .map(|r| (r.v.map_or(0.0, |v| v[axis]), r.a.map_or(0.0, |a| a[axis])))
                    .unzip(),
                (Some(_), None) => rows
                    .iter()
                    .map(|r| (r.v.map_or(0.0, |v| v[axis]), f64::NAN))
                    .unzip(),
                _ => {
                    // natural cubic spline: second derivatives m_i with m_0 = m_n = 0
                    let mut m = DMatrix::<f64>::zeros(n + 1, n + 1);
                    let mut rhs = DVector::<f64>::zeros(n + 1);
                    m[(0, 0)] = 1.0;
                    m[(n, n)] = 1.0;
                    for i in 1..n {
                        m[(i, i - 1)] = h[i - 1];
                        m[(i, i)] = 2.0 * (h[i - 1] + h[i]);
                        m[(i, i + 1)] = h[i];
                        rhs[i] = 6.0
                            * ((rows[i + 1].p[axis] - rows[i].p[axis]) / h[i]
                                - (rows[i].p[axis] - rows[i - 1].p[axis]) / h[i - 1]);
                    }
                    let mm = m.lu().solve(&rhs).unwrap_or_else(|| DVector::zeros(n + 1));
                    // slope at each row from the spline
                    let v = (0..=n)
                        .map(|i| {
                            if i < n {
                                (rows[i + 1].p[axis] - rows[i].p[axis]) / h[i]
                                    - h[i] * (2.0 * mm[i] + mm[i + 1]) / 6.0
                            } else {
                                (rows[n].p[axis] - rows[n - 1].p[axis]) / h[n - 1]
                                    + h[n - 1] * (mm[n - 1] + 2.0 * mm[n]) / 6.0
                            }
                        })
                        .collect();
                    (v, mm.iter().copied().collect())
                }
            };
            for i in 0..n {
                let (p0, p1) = (rows[i].p[axis], rows[i + 1].p[axis]);
                let hi = h[i];
                coeffs[i][axis] = if a[i].is_nan() {
                    // cubic Hermite: zero the quintic terms by fitting curvature-free ends
                    let (v0, v1) = (v[i] * hi, v[i + 1] * hi);
                    let c2 = 3.0 * (p1 - p0) - 2.0 * v0 - v1;
                    let c3 = 2.0 * (p0 - p1) + v0 + v1;
                    [p0, v0, c2, c3, 0.0, 0.0]
                } else {
                    hermite5(
                        p0,
                        v[i] * hi,
                        a[i] * hi * hi,
                        p1,
                        v[i + 1] * hi,
                        a[i + 1] * hi * hi,
                    )
                };
            }
        }
        let yaw = rows[0].yaw.map(|_| {
            let mut out: Vec<f64> = Vec::with_capacity(rows.len());
            for r in rows {
                let y = r.yaw.unwrap_or(0.0);
                let y = match out.last() {
                    Some(prev) => {
                        prev + (y - prev + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                            - std::f64::consts::PI
                    }
                    None => y,
                };
                out.push(y);
            }
            out
        });
        Self {
            t: rows.iter().map(|r| r.t).collect(),
            coeffs,
            yaw,
        }
    }

    /// Position, velocity, acceleration, jerk at `t_s`, and yaw with its rate if the file
    /// has it.
    pub fn eval(&self, t_s: f64) -> ([[f64; 3]; 4], Option<(f64, f64)>) {
        let n = self.coeffs.len();
        let (first, last) = (self.t[0], self.t[n]);
        let outside = t_s < first || t_s > last;
        let t = t_s.clamp(first, last);
        let i = self.t[1..].iter().position(|k| t < *k).unwrap_or(n - 1);
        let h = self.t[i + 1] - self.t[i];
        let tau = ((t - self.t[i]) / h).clamp(0.0, 1.0);
        let mut out = [[0.0; 3]; 4];
        for axis in 0..3 {
            let c = &self.coeffs[i][axis];
            for (k, d) in out.iter_mut().enumerate() {
                if k > 0 && outside {
                    continue;
                }
                let mut v = 0.0;
                for (j, cj) in c.iter().enumerate().skip(k) {
                    let falling: f64 = ((j - k + 1)..=j).map(|x| x as f64).product();
                    v += cj * falling * tau.powi((j - k) as i32);
                }
                d[axis] = v / h.powi(k as i32);
            }
        }
        let yaw = self.yaw.as_ref().map(|y| {
            let rate = if outside { 0.0 } else { (y[i + 1] - y[i]) / h };
            (y[i] + (y[i + 1] - y[i]) * tau, rate)
        });
        (out, yaw)
    }

    /// Time of the last row \[s\].
    pub fn end_s(&self) -> f64 {
        self.t.last().copied().unwrap_or(0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fd_check(tr: &Track, times: &[f64], orders: usize) {
        let e = 1e-6;
        for &t in times {
            let (a, b, m) = (tr.eval(t - e).0, tr.eval(t + e).0, tr.eval(t).0);
            for k in 0..orders {
                for ax in 0..3 {
                    let fd = (b[k][ax] - a[k][ax]) / (2.0 * e);
                    assert!(
                        (fd - m[k + 1][ax]).abs() < 1e-4 * (1.0 + fd.abs()),
                        "t {t} derivative {} axis {ax}: {fd} vs {}",
                        k + 1,
                        m[k + 1][ax]
                    );
                }
            }
        }
    }

    #[test]
    fn positions_only_give_a_natural_spline_through_every_row() {
        let csv = "t_s,x_m,y_m,z_m\n0,0,0,1\n1,1,0,1.5\n2.5,1,2,2\n4,0,1,1\n";
        let tr = Track::from_csv(csv).unwrap();
        for (t, p) in [
            (0.0, [0.0, 0.0, 1.0]),
            (1.0, [1.0, 0.0, 1.5]),
            (2.5, [1.0, 2.0, 2.0]),
        ] {
            let got = tr.eval(t).0[0];
            assert!(
                got.iter().zip(p).all(|(a, b)| (a - b).abs() < 1e-12),
                "{t}: {got:?}"
            );
        }
        fd_check(&tr, &[0.4, 1.7, 3.1], 3);
        // continuous acceleration at an interior row
        let (a, b) = (tr.eval(1.0 - 1e-9).0[2], tr.eval(1.0 + 1e-9).0[2]);
        assert!((a[0] - b[0]).abs() < 1e-6, "{a:?} {b:?}");
    }

    #[test]
    fn given_velocities_and_accelerations_are_met_at_every_row() {
        let csv = "t_s,x_m,y_m,z_m,vx_m_s,vy_m_s,vz_m_s,ax_m_s2,ay_m_s2,az_m_s2,yaw_rad\n\
                   0,0,0,1,0,0,0,0,0,0,3.0\n\
                   2,2,1,1,1.5,0.5,0,0.2,0,0,-3.0\n\
                   4,5,1,2,0,0,0,0,0,0,-2.5\n";
        let tr = Track::from_csv(csv).unwrap();
        let (d, yaw) = tr.eval(2.0);
        assert!(
            (d[1][0] - 1.5).abs() < 1e-9 && (d[2][0] - 0.2).abs() < 1e-9,
            "{d:?}"
        );
        fd_check(&tr, &[0.5, 1.9, 3.3], 3);
        // yaw unwrapped across ±π: from 3.0 to −3.0 is +0.28 rad, not −6
        let (y, rate) = yaw.unwrap();
        assert!((y - (-3.0 + std::f64::consts::TAU)).abs() < 1e-9, "{y}");
        assert!(rate.abs() < 1.0, "{rate}");
    }

    #[test]
    fn bad_files_name_the_line_and_the_column() {
        for (csv, want) in [
            ("t_s,x_m,y_m\n0,0,0\n1,0,0\n", "column `z_m`"),
            ("t_s,x_m,y_m,z_m\n0,0,0,1\n0,1,0,1\n", "line 3, column t_s"),
            (
                "t_s,x_m,y_m,z_m\n0,0,0,1\n1,0,0,1\n0.5,0,0,1\n",
                "line 4, column t_s",
            ),
            (
                "t_s,x_m,y_m,z_m\n0,0,0,1\n1,nan,0,1\n",
                "line 3, column x_m",
            ),
            (
                "t_s,x_m,y_m,z_m\n0,0,0,1\n1,abc,0,1\n",
                "line 3, column x_m",
            ),
            ("t_s,x_m,y_m,z_m\n0,0,0,1\n", "at least two"),
            (
                "t_s,x_m,y_m,z_m,vx_m_s\n0,0,0,1,0\n1,0,0,1,0\n",
                "all three or none",
            ),
        ] {
            let e = Track::from_csv(csv).unwrap_err();
            assert!(e.contains(want), "{csv:?}: {e}");
        }
    }
}
