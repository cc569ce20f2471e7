//! Figures of an experiment, as the paper draws them: the 3-D helix with every controller
//! (Figs. 3, 7), per-axis tracking and error curves (Figs. 4–5, 8–9) and the four motor speeds
//! (Figs. 6, 10). Each figure is written as PNG (plotters' bitmap backend) and SVG from the
//! runs' `trajectory.csv`.
//!
//! Text is rendered with plotters' `ab_glyph` backend from a TrueType font found at run time:
//! `$QUADRIG_FONT`, or DejaVu Sans from Debian's `fonts-dejavu-core`. Without a font every figure
//! fails with a message saying so; the caller reports that and goes on.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow, bail};
use plotters::coord::Shift;
use plotters::prelude::*;

/// Where a sans-serif TrueType font is looked for, after `$QUADRIG_FONT`.
const FONT_PATHS: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

/// Line colours of the pairs (matplotlib's tab10).
const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// At most this many points per curve (the 1 kHz trajectory is decimated).
const MAX_POINTS: usize = 2000;

fn pe<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("{e}")
}

/// Registers the font once; later calls return the first outcome.
fn ensure_font() -> Result<()> {
    static FONT: OnceLock<std::result::Result<String, String>> = OnceLock::new();
    let outcome = FONT.get_or_init(|| {
        let mut candidates: Vec<PathBuf> = Vec::new();
        if let Some(p) = std::env::var_os("QUADRIG_FONT") {
            candidates.push(PathBuf::from(p));
        }
        candidates.extend(FONT_PATHS.iter().map(PathBuf::from));
        for path in &candidates {
            let Ok(bytes) = std::fs::read(path) else {
                continue;
            };
            // The font registry keeps `&'static [u8]`: the bytes live for the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                return Ok(path.display().to_string());
            }
        }
        Err(format!(
            "no usable TrueType font: set QUADRIG_FONT to a .ttf file or install \
             fonts-dejavu-core (looked in {})",
            candidates
                .iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ))
    });
    outcome.as_ref().map(|_| ()).map_err(|e| anyhow!("{e}"))
}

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

/// A figure drawable on any plotters backend.
trait Figure {
    fn size(&self) -> (u32, u32);
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>;
}

/// Writes `<stem>.png` and `<stem>.svg`.
fn render<F: Figure>(fig: &F, stem: &Path) -> Result<Vec<PathBuf>> {
    ensure_font()?;
    let png = stem.with_extension("png");
    {
        let root = BitMapBackend::new(&png, fig.size()).into_drawing_area();
        fig.draw(&root)
            .with_context(|| format!("drawing {}", png.display()))?;
        root.present()
            .map_err(pe)
            .with_context(|| format!("writing {}", png.display()))?;
    }
    let svg = stem.with_extension("svg");
    {
        let root = SVGBackend::new(&svg, fig.size()).into_drawing_area();
        fig.draw(&root)
            .with_context(|| format!("drawing {}", svg.display()))?;
        root.present()
            .map_err(pe)
            .with_context(|| format!("writing {}", svg.display()))?;
    }
    Ok(vec![png, svg])
}

fn range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    (lo - pad)..(hi + pad)
}

fn color(i: usize) -> RGBColor {
    COLORS[i % COLORS.len()]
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
        chart
            .configure_series_labels()
            .label_font(("sans-serif", 16))
            .border_style(BLACK)
            .background_style(WHITE.mix(0.9))
            .position(SeriesLabelPosition::UpperLeft)
            .draw()
            .map_err(pe)?;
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
                chart
                    .configure_series_labels()
                    .label_font(("sans-serif", 15))
                    .border_style(BLACK)
                    .background_style(WHITE.mix(0.9))
                    .position(SeriesLabelPosition::UpperRight)
                    .draw()
                    .map_err(pe)?;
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
                chart
                    .configure_series_labels()
                    .label_font(("sans-serif", 14))
                    .border_style(BLACK)
                    .background_style(WHITE.mix(0.9))
                    .position(SeriesLabelPosition::UpperRight)
                    .draw()
                    .map_err(pe)?;
            }
        }
        Ok(())
    }
}

/// Every figure of one scenario from `(label, trajectory.csv)` of each pair. Returns, per
/// figure, its description and the files written or why it failed.
pub fn scenario_plots(
    dir: &Path,
    scenario: &str,
    runs: &[(String, PathBuf)],
) -> Vec<(String, Result<Vec<PathBuf>>)> {
    let names = [
        ("helix3d", "3-D helix, every pair (Figs. 3, 7)"),
        ("tracking", "x, y, z against the reference (Figs. 4, 8)"),
        ("errors", "tracking errors per axis (Figs. 5, 9)"),
        ("motors", "rotor speeds (Figs. 6, 10)"),
    ];
    let describe = |d: &str| format!("`{scenario}` {d}");
    let traces: Result<Vec<Trace>> = (|| {
        if runs.is_empty() {
            bail!("no successful run to plot");
        }
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        runs.iter().map(|(l, p)| read_trace(l, p)).collect()
    })();
    let traces = match traces {
        Ok(t) => t,
        Err(e) => {
            let msg = format!("{e:#}");
            return names
                .iter()
                .map(|(_, d)| (describe(d), Err(anyhow!("{msg}"))))
                .collect();
        }
    };
    let stem = |n: &str| dir.join(format!("{scenario}-{n}"));
    vec![
        (
            describe(names[0].1),
            render(
                &Helix3d {
                    title: format!("{scenario}: helix tracking (x, y horizontal; z up) [m]"),
                    traces: &traces,
                },
                &stem(names[0].0),
            ),
        ),
        (
            describe(names[1].1),
            render(
                &Axes3 {
                    title: format!("{scenario}: position and reference"),
                    traces: &traces,
                    errors: false,
                },
                &stem(names[1].0),
            ),
        ),
        (
            describe(names[2].1),
            render(
                &Axes3 {
                    title: format!("{scenario}: tracking error"),
                    traces: &traces,
                    errors: true,
                },
                &stem(names[2].0),
            ),
        ),
        (
            describe(names[3].1),
            render(
                &Motors {
                    title: format!("{scenario}: rotor speeds"),
                    traces: &traces,
                },
                &stem(names[3].0),
            ),
        ),
    ]
}

/// Log-spaced bins per decade of the latency histograms.
const BINS_PER_DECADE: f64 = 20.0;

/// One process's histograms from `histograms.json`, re-binned on a log axis: per metric, the
/// `(bin centre µs, count)` of every non-empty bin.
type Spectra = Vec<(String, Vec<(f64, f64)>)>;

fn rebin(buckets: &[(u64, u64)]) -> Vec<(f64, f64)> {
    let mut bins: std::collections::BTreeMap<i64, u64> = std::collections::BTreeMap::new();
    for &(v_ns, n) in buckets {
        let us = (v_ns.max(1) as f64) / 1e3;
        *bins
            .entry((us.log10() * BINS_PER_DECADE).floor() as i64)
            .or_default() += n;
    }
    let (Some(lo), Some(hi)) = (
        bins.keys().next().copied(),
        bins.keys().next_back().copied(),
    ) else {
        return Vec::new();
    };
    // Every bin between the first and the last, empty ones at the axis floor, so that the
    // curve is the histogram's outline rather than a line across gaps.
    (lo..=hi)
        .map(|b| {
            let n = bins.get(&b).copied().unwrap_or(0);
            (
                10f64.powf((b as f64 + 0.5) / BINS_PER_DECADE),
                if n == 0 { HIST_FLOOR } else { n as f64 },
            )
        })
        .collect()
}

/// Where an empty bin is drawn on the log count axis (below 1).
const HIST_FLOOR: f64 = 0.8;

/// The run's latency histograms: a log–log panel per process, a curve per metric.
struct Histograms {
    processes: Vec<(String, Spectra)>,
}

impl Figure for Histograms {
    fn size(&self) -> (u32, u32) {
        (
            1200,
            80 + 360 * self.processes.len().div_ceil(2).max(1) as u32,
        )
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(pe)?;
        let root = root
            .margin(12, 0, 0, 0)
            .titled(
                "latency and compute histograms (log-log)",
                ("sans-serif", 26),
            )
            .map_err(pe)?;
        let panels = root.split_evenly((self.processes.len().div_ceil(2).max(1), 2));
        for ((name, spectra), area) in self.processes.iter().zip(panels.iter()) {
            let xs = spectra.iter().flat_map(|(_, b)| b.iter().map(|p| p.0));
            let x_lo = xs.clone().fold(f64::INFINITY, f64::min).min(1.0);
            let x_hi = xs.fold(0.0f64, f64::max).max(10.0) * 1.5;
            let y_hi = spectra
                .iter()
                .flat_map(|(_, b)| b.iter().map(|p| p.1))
                .fold(1.0f64, f64::max)
                * 2.0;
            let mut chart = ChartBuilder::on(area)
                .caption(name, ("sans-serif", 18))
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(65)
                .build_cartesian_2d(
                    (x_lo * 0.7..x_hi).log_scale(),
                    (HIST_FLOOR..y_hi).log_scale(),
                )
                .map_err(pe)?;
            chart
                .configure_mesh()
                .x_desc("µs")
                .y_desc("cycles")
                .label_style(("sans-serif", 14))
                .light_line_style(BLACK.mix(0.05))
                .draw()
                .map_err(pe)?;
            for (i, (metric, bins)) in spectra.iter().enumerate() {
                let c = color(i);
                chart
                    .draw_series(LineSeries::new(bins.iter().copied(), c.stroke_width(2)))
                    .map_err(pe)?
                    .label(metric.as_str())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 24, y)], c.stroke_width(2))
                    });
            }
            chart
                .configure_series_labels()
                .label_font(("sans-serif", 14))
                .border_style(BLACK)
                .background_style(WHITE.mix(0.9))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(pe)?;
        }
        Ok(())
    }
}

/// One process's panel of the miss timeline: name, period \[µs\], and each miss as
/// `(t s, µs, kind)`.
type ProcessMisses = (String, f64, Vec<(f64, f64, String)>);

/// Deadline misses over the run: a panel per process, one marker per miss at its time, how
/// late it started (late starts) or when its work ended (overruns), with the period drawn.
struct MissTimeline {
    duration_s: f64,
    processes: Vec<ProcessMisses>,
}

impl Figure for MissTimeline {
    fn size(&self) -> (u32, u32) {
        (1200, 80 + 260 * self.processes.len().max(1) as u32)
    }

    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(pe)?;
        let root = root
            .margin(12, 0, 0, 0)
            .titled("deadline misses over the run", ("sans-serif", 26))
            .map_err(pe)?;
        let panels = root.split_evenly((self.processes.len().max(1), 1));
        let kinds = ["late-start", "overrun", "late-start+overrun", "skipped"];
        for ((name, period_us, misses), area) in self.processes.iter().zip(panels.iter()) {
            let y_hi = misses
                .iter()
                .map(|m| m.1)
                .fold(*period_us, f64::max)
                .max(1.0)
                * 3.0;
            let mut chart = ChartBuilder::on(area)
                .caption(
                    format!("{name}: {} misses", misses.len()),
                    ("sans-serif", 18),
                )
                .margin(10)
                .x_label_area_size(35)
                .y_label_area_size(65)
                .build_cartesian_2d(0.0..self.duration_s.max(1e-3), (1.0..y_hi).log_scale())
                .map_err(pe)?;
            chart
                .configure_mesh()
                .x_desc("t [s]")
                .y_desc("late start / end of work [µs]")
                .label_style(("sans-serif", 14))
                .light_line_style(BLACK.mix(0.05))
                .draw()
                .map_err(pe)?;
            chart
                .draw_series(LineSeries::new(
                    [(0.0, *period_us), (self.duration_s, *period_us)],
                    BLACK.mix(0.5).stroke_width(1),
                ))
                .map_err(pe)?
                .label("period (deadline)")
                .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], BLACK.mix(0.5)));
            for (i, kind) in kinds.iter().enumerate() {
                let c = color(i + 3);
                let pts: Vec<(f64, f64)> = misses
                    .iter()
                    .filter(|m| m.2 == *kind)
                    .map(|m| (m.0, m.1.max(1.0)))
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                chart
                    .draw_series(pts.into_iter().map(|p| Circle::new(p, 3, c.filled())))
                    .map_err(pe)?
                    .label(*kind)
                    .legend(move |(x, y)| Circle::new((x + 12, y), 3, c.filled()));
            }
            chart
                .configure_series_labels()
                .label_font(("sans-serif", 14))
                .border_style(BLACK)
                .background_style(WHITE.mix(0.9))
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(pe)?;
        }
        Ok(())
    }
}

/// The timing figures of a realtime run in `dir`: `latency-histograms` from `histograms.json`
/// and `misses-timeline` from `misses.csv`, times relative to the run's epoch, over
/// `duration_s`. `periods` gives the period \[ns\] of each process that ran. Returns, per
/// figure, its description and the files written or why it failed.
pub fn timing_plots(
    dir: &Path,
    epoch_ns: u64,
    duration_s: f64,
    periods: &[(&str, u64)],
) -> Vec<(String, Result<Vec<PathBuf>>)> {
    let histograms = (|| -> Result<Vec<PathBuf>> {
        let path = dir.join("histograms.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        let mut processes = Vec::new();
        for (name, _) in periods {
            let Some(obj) = v[*name].as_object() else {
                continue;
            };
            let spectra: Spectra = obj
                .iter()
                .map(|(metric, b)| {
                    let buckets: Vec<(u64, u64)> =
                        serde_json::from_value(b.clone()).unwrap_or_default();
                    (metric.clone(), rebin(&buckets))
                })
                .filter(|(_, b)| !b.is_empty())
                .collect();
            processes.push(((*name).to_owned(), spectra));
        }
        render(&Histograms { processes }, &dir.join("latency-histograms"))
    })();
    let timeline = (|| -> Result<Vec<PathBuf>> {
        let rows = crate::report::read_misses(&dir.join("misses.csv"))?;
        let last_s = rows
            .iter()
            .map(|r| r.scheduled_ns.saturating_sub(epoch_ns) as f64 * 1e-9)
            .fold(0.0f64, f64::max);
        let duration_s = duration_s.max(last_s);
        let processes = periods
            .iter()
            .map(|(name, period_ns)| {
                let misses = rows
                    .iter()
                    .filter(|r| r.process == *name)
                    .map(|r| {
                        let t = r.scheduled_ns.saturating_sub(epoch_ns) as f64 * 1e-9;
                        let us = match r.kind.as_str() {
                            "late-start" => r.late_ns as f64 / 1e3,
                            "skipped" => *period_ns as f64 / 1e3,
                            _ => r.end_ns as f64 / 1e3,
                        };
                        (t, us, r.kind.clone())
                    })
                    .collect();
                ((*name).to_owned(), *period_ns as f64 / 1e3, misses)
            })
            .collect();
        render(
            &MissTimeline {
                duration_s,
                processes,
            },
            &dir.join("misses-timeline"),
        )
    })();
    vec![
        ("latency histograms".to_owned(), histograms),
        ("deadline-miss timeline".to_owned(), timeline),
    ]
}
