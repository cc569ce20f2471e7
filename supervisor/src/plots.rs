//! The supervisor's figures and the kit every figure of the rig is drawn with. A realtime
//! run's timing figures are drawn here: its latency histograms (`histograms.json`) and its
//! deadline-miss timeline (`misses.csv`). The kit ([`Figure`], [`render`], [`color`],
//! [`range`]) writes a figure as PNG (plotters' bitmap backend) and SVG; the lab draws the
//! experiments' figures with it.
//!
//! Text is rendered with plotters' `ab_glyph` backend from a TrueType font found at run time:
//! `$QUADRIG_FONT`, or DejaVu Sans from Debian's `fonts-dejavu-core`. Without a font every figure
//! fails with a message saying so; the caller reports that and goes on.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{Context, Result, anyhow};
use plotters::coord::{CoordTranslate, Shift};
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

/// A plotters error as an [`anyhow::Error`] (plotters' errors borrow their backend).
pub fn pe<E: std::fmt::Display>(e: E) -> anyhow::Error {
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

/// A figure drawable on any plotters backend.
pub trait Figure {
    /// Width and height, px.
    fn size(&self) -> (u32, u32);
    /// Draws the figure on `root`.
    fn draw<DB: DrawingBackend>(&self, root: &DrawingArea<DB, Shift>) -> Result<()>;
}

/// Writes `<stem>.png` and `<stem>.svg`; returns their paths.
pub fn render<F: Figure>(fig: &F, stem: &Path) -> Result<Vec<PathBuf>> {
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

/// An axis range over the finite `values`, padded by 5 % (`0..1` where there are none).
pub fn range(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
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

/// Draws the series' legend of `chart` at `position`, its labels `font_px` high, on a
/// white box with a black border (every figure's).
pub fn legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    font_px: u32,
    position: SeriesLabelPosition,
) -> Result<()> {
    chart
        .configure_series_labels()
        .label_font(("sans-serif", font_px))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .position(position)
        .draw()
        .map_err(pe)?;
    Ok(())
}

/// The `i`-th line colour.
pub fn color(i: usize) -> RGBColor {
    COLORS[i % COLORS.len()]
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
            legend(&mut chart, 14, SeriesLabelPosition::UpperRight)?;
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
            legend(&mut chart, 14, SeriesLabelPosition::UpperRight)?;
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
