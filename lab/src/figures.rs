//! Figures of an experiment, as the paper draws them: the 3-D helix with every controller
//! (Figs. 3, 7), per-axis tracking and error curves (Figs. 4–5, 8–9) and the four motor speeds
//! (Figs. 6, 10). Each figure is written as PNG and SVG from the runs' `trajectory.csv`, with
//! the supervisor's drawing kit ([`supervisor::plots`]: the font, the colours, the backends).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, anyhow, bail};
use plotters::coord::Shift;
use plotters::prelude::*;

use supervisor::plots::{Figure, color, legend, pe, range, render};

use crate::parallel;

/// At most this many points per curve (the 1 kHz trajectory is decimated).
const MAX_POINTS: usize = 2000;

/// One run's curves, decimated.
#[derive(Debug, Clone)]
pub struct Trace {
    /// Pair label.
    pub label: String,
    /// Time \[s\].
    pub t: Vec<f64>,
    /// Reference position x, y, z \[m\].
    pub reference: [Vec<f64>; 3],
    /// Position x, y, z \[m\].
    pub position: [Vec<f64>; 3],
    /// Rotor speeds 1–4 \[rad/s\].
    pub rotors: [Vec<f64>; 4],
}

impl Trace {
    fn error(&self, axis: usize) -> impl Iterator<Item = f64> + '_ {
        self.position[axis]
            .iter()
            .zip(&self.reference[axis])
            .map(|(p, r)| p - r)
    }
}

/// Reads the columns the figures need from a run's `trajectory.csv`.
pub fn read_trace(label: &str, path: &Path) -> Result<Trace> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .ok_or_else(|| anyhow!("{}: empty", path.display()))?
        .split(',')
        .collect();
    let names = [
        "t_s",
        "ref_x_m",
        "ref_y_m",
        "ref_z_m",
        "x_m",
        "y_m",
        "z_m",
        "rotor1_rad_s",
        "rotor2_rad_s",
        "rotor3_rad_s",
        "rotor4_rad_s",
    ];
    let mut cols = [0usize; 11];
    for (c, name) in cols.iter_mut().zip(names) {
        *c = header
            .iter()
            .position(|h| *h == name)
            .ok_or_else(|| anyhow!("{}: no column {name}", path.display()))?;
    }
    let rows: Vec<&str> = lines.filter(|l| !l.is_empty()).collect();
    if rows.is_empty() {
        bail!("{}: no rows", path.display());
    }
    let stride = rows.len().div_ceil(MAX_POINTS).max(1);
    let mut v: [Vec<f64>; 11] = Default::default();
    for (i, line) in rows.iter().enumerate() {
        if i % stride != 0 && i + 1 != rows.len() {
            continue;
        }
        let fields: Vec<&str> = line.split(',').collect();
        for (k, &c) in cols.iter().enumerate() {
            let x: f64 = fields
                .get(c)
                .and_then(|s| s.parse().ok())
                .ok_or_else(|| anyhow!("{}: line {}: bad {}", path.display(), i + 2, names[k]))?;
            v[k].push(x);
        }
    }
    let [t, rx, ry, rz, x, y, z, r1, r2, r3, r4] = v;
    Ok(Trace {
        label: label.to_owned(),
        t,
        reference: [rx, ry, rz],
        position: [x, y, z],
        rotors: [r1, r2, r3, r4],
    })
}

/// Figs. 3 / 7: the helix in 3-D, reference and every pair.
struct Helix3d<'a> {
    title: String,
    traces: &'a [Trace],
}

impl Figure for Helix3d<'_> {
    fn size(&self) -> (u32, u32) {
        (1000, 850)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(pe)?;
        let all = |axis: usize| {
            self.traces
                .iter()
                .flat_map(move |t| t.position[axis].iter().chain(&t.reference[axis]).copied())
        };
        let (xr, yr, zr) = (range(all(0)), range(all(1)), range(all(2)));
        // plotters' 3-D y axis is the vertical one: plot (x, z, y).
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, ("sans-serif", 24))
            .margin(20)
            .build_cartesian_3d(xr, zr, yr)
            .map_err(pe)?;
        chart.with_projection(|mut pb| {
            pb.pitch = 0.35;
            pb.yaw = 0.7;
            pb.scale = 0.85;
            pb.into_matrix()
        });
        chart
            .configure_axes()
            .light_grid_style(BLACK.mix(0.08))
            .max_light_lines(4)
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(pe)?;
        if let Some(first) = self.traces.first() {
            let pts: Vec<(f64, f64, f64)> = (0..first.t.len())
                .map(|i| {
                    (
                        first.reference[0][i],
                        first.reference[2][i],
                        first.reference[1][i],
                    )
                })
                .collect();
            chart
                .draw_series(LineSeries::new(pts, BLACK.stroke_width(2)))
                .map_err(pe)?
                .label("reference")
                .legend(|(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(2))
                });
        }
        for (i, t) in self.traces.iter().enumerate() {
            let c = color(i);
            let pts: Vec<(f64, f64, f64)> = (0..t.t.len())
                .map(|k| (t.position[0][k], t.position[2][k], t.position[1][k]))
                .collect();
            chart
                .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                .map_err(pe)?
                .label(t.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(2))
                });
        }
        legend(&mut chart, 16, SeriesLabelPosition::UpperLeft)?;
        Ok(())
    }
}

/// Figs. 4 / 8 (positions with the reference) and 5 / 9 (errors): one panel per axis.
struct Axes3<'a> {
    title: String,
    traces: &'a [Trace],
    errors: bool,
}

impl Figure for Axes3<'_> {
    fn size(&self) -> (u32, u32) {
        (1200, 1100)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(pe)?;
        let root = root
            .margin(12, 0, 0, 0)
            .titled(&self.title, ("sans-serif", 26))
            .map_err(pe)?;
        let panels = root.split_evenly((3, 1));
        let t_range = range(self.traces.iter().flat_map(|t| t.t.iter().copied()));
        let t_range = t_range.start.max(0.0)..t_range.end;
        for (axis, area) in panels.iter().enumerate() {
            let name = ["x", "y", "z"][axis];
            let values: Vec<f64> = if self.errors {
                self.traces.iter().flat_map(|t| t.error(axis)).collect()
            } else {
                self.traces
                    .iter()
                    .flat_map(|t| t.position[axis].iter().chain(&t.reference[axis]).copied())
                    .collect()
            };
            let mut chart = ChartBuilder::on(area)
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(70)
                .build_cartesian_2d(t_range.clone(), range(values.into_iter()))
                .map_err(pe)?;
            let y_desc = if self.errors {
                format!("{name} − {name}_ref [m]")
            } else {
                format!("{name} [m]")
            };
            chart
                .configure_mesh()
                .x_desc("t [s]")
                .y_desc(y_desc)
                .label_style(("sans-serif", 15))
                .light_line_style(BLACK.mix(0.05))
                .draw()
                .map_err(pe)?;
            if !self.errors {
                if let Some(first) = self.traces.first() {
                    let pts: Vec<(f64, f64)> = first
                        .t
                        .iter()
                        .zip(&first.reference[axis])
                        .map(|(a, b)| (*a, *b))
                        .collect();
                    chart
                        .draw_series(DashedLineSeries::new(pts, 10, 6, BLACK.stroke_width(2)))
                        .map_err(pe)?
                        .label("reference")
                        .legend(|(x, y)| {
                            PathElement::new(vec![(x, y), (x + 24, y)], BLACK.stroke_width(2))
                        });
                }
            } else {
                chart
                    .draw_series(LineSeries::new(
                        vec![(t_range.start, 0.0), (t_range.end, 0.0)],
                        BLACK.mix(0.5),
                    ))
                    .map_err(pe)?;
            }
            for (i, t) in self.traces.iter().enumerate() {
                let c = color(i);
                let pts: Vec<(f64, f64)> = if self.errors {
                    t.t.iter().copied().zip(t.error(axis)).collect()
                } else {
                    t.t.iter()
                        .zip(&t.position[axis])
                        .map(|(a, b)| (*a, *b))
                        .collect()
                };
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                    .map_err(pe)?
                    .label(t.label.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(2))
                    });
            }
            if axis == 0 {
                legend(&mut chart, 15, SeriesLabelPosition::UpperRight)?;
            }
        }
        Ok(())
    }
}

/// Figs. 6 / 10: the four rotor speeds, one panel per pair.
struct Motors<'a> {
    title: String,
    traces: &'a [Trace],
}

impl Motors<'_> {
    fn grid(&self) -> (usize, usize) {
        let cols = if self.traces.len() > 1 { 2 } else { 1 };
        (self.traces.len().div_ceil(cols).max(1), cols)
    }
}

impl Figure for Motors<'_> {
    fn size(&self) -> (u32, u32) {
        let (rows, _) = self.grid();
        (1200, 80 + 320 * rows as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(pe)?;
        let root = root
            .margin(12, 0, 0, 0)
            .titled(&self.title, ("sans-serif", 26))
            .map_err(pe)?;
        let panels = root.split_evenly(self.grid());
        let w_range = range(
            self.traces
                .iter()
                .flat_map(|t| t.rotors.iter().flatten().copied()),
        );
        let t_range = range(self.traces.iter().flat_map(|t| t.t.iter().copied()));
        let t_range = t_range.start.max(0.0)..t_range.end;
        for (i, (t, area)) in self.traces.iter().zip(panels.iter()).enumerate() {
            let mut chart = ChartBuilder::on(area)
                .caption(&t.label, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(65)
                .build_cartesian_2d(t_range.clone(), w_range.clone())
                .map_err(pe)?;
            chart
                .configure_mesh()
                .x_desc("t [s]")
                .y_desc("ω [rad/s]")
                .label_style(("sans-serif", 14))
                .light_line_style(BLACK.mix(0.05))
                .draw()
                .map_err(pe)?;
            for (r, w) in t.rotors.iter().enumerate() {
                let c = color(r);
                let pts: Vec<(f64, f64)> = t.t.iter().zip(w).map(|(a, b)| (*a, *b)).collect();
                chart
                    .draw_series(LineSeries::new(pts, c.stroke_width(1)))
                    .map_err(pe)?
                    .label(format!("ω{}", r + 1))
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(2))
                    });
            }
            if i == 0 {
                legend(&mut chart, 14, SeriesLabelPosition::UpperRight)?;
            }
        }
        Ok(())
    }
}

/// The figures of a scenario.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Helix3d,
    Tracking,
    Errors,
    Motors,
}

/// Each figure: what it is, its files' name, what the report calls it.
const FIGURES: [(Kind, &str, &str); 4] = [
    (
        Kind::Helix3d,
        "helix3d",
        "3-D helix, every pair (Figs. 3, 7)",
    ),
    (
        Kind::Tracking,
        "tracking",
        "x, y, z against the reference (Figs. 4, 8)",
    ),
    (
        Kind::Errors,
        "errors",
        "tracking errors per axis (Figs. 5, 9)",
    ),
    (Kind::Motors, "motors", "rotor speeds (Figs. 6, 10)"),
];

/// Every figure of one scenario from `(label, trajectory.csv)` of each pair, the runs read and
/// the figures drawn on up to `jobs` threads. Returns, per figure, its description and the
/// files written or why it failed.
pub fn scenario_plots(
    dir: &Path,
    scenario: &str,
    runs: &[(String, PathBuf)],
    jobs: usize,
) -> Vec<(String, Result<Vec<PathBuf>>)> {
    let describe = |d: &str| format!("`{scenario}` {d}");
    let every_one_failed = |e: anyhow::Error| {
        let msg = format!("{e:#}");
        FIGURES
            .iter()
            .map(|(_, _, d)| (describe(d), Err(anyhow!("{msg}"))))
            .collect()
    };
    let traces: Result<Vec<Trace>> = (|| {
        if runs.is_empty() {
            bail!("no successful run to plot");
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        parallel::map(jobs, runs, |(l, p)| read_trace(l, p))?
            .into_iter()
            .collect()
    })();
    let traces = match traces {
        Ok(t) => t,
        Err(e) => return every_one_failed(e),
    };
    let traces = &traces;
    let draw = |&(kind, name, _): &(Kind, &str, &str)| {
        let stem = dir.join(format!("{scenario}-{name}"));
        match kind {
            Kind::Helix3d => render(
                &Helix3d {
                    title: format!("{scenario}: helix tracking (x, y horizontal; z up) [m]"),
                    traces,
                },
                &stem,
            ),
            Kind::Tracking | Kind::Errors => render(
                &Axes3 {
                    title: if kind == Kind::Errors {
                        format!("{scenario}: tracking error")
                    } else {
                        format!("{scenario}: position and reference")
                    },
                    traces,
                    errors: kind == Kind::Errors,
                },
                &stem,
            ),
            Kind::Motors => render(
                &Motors {
                    title: format!("{scenario}: rotor speeds"),
                    traces,
                },
                &stem,
            ),
        }
    };
    match parallel::map(jobs, &FIGURES, draw) {
        Ok(drawn) => FIGURES
            .iter()
            .zip(drawn)
            .map(|((_, _, d), r)| (describe(d), r))
            .collect(),
        Err(e) => every_one_failed(e),
    }
}
