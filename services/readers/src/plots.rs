//! PNG plots for reports and experiments (plotters, bitmap backend).
//!
//! Inputs are in the cell's SI units (m, s) and are drawn in the units people
//! read: paths in mm (details in um), contour error in um. Every function
//! filters non-finite points, thins series longer than `MAX_POINTS` (a 60 s run
//! has 1.2 M samples; a PNG a few thousand pixels wide shows no more), and
//! returns an error instead of panicking when there is nothing to draw.
//!
//! Path plots keep one scale for all three axes (a circle stays round): a 3-D
//! view and the three projections, x-y (top), x-z and y-z, on one image.

use anyhow::{anyhow, bail, Context, Result};
use plotters::prelude::*;
use std::path::Path;

/// Points drawn per series at most; longer series are thinned evenly.
pub const MAX_POINTS: usize = 20_000;

const FONT: &str = "sans-serif";

/// Where a sans-serif TrueType font is looked for, after `$CELL_PLOT_FONT` and
/// fontconfig's answer. plotters renders text with ab_glyph from font bytes
/// registered here: its font-kit path drops glyphs that reach left of their
/// origin (the `j` of "ijc" vanished), and ab_glyph needs no system library
/// at build time.
const FONT_FILES: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];

fn font_file() -> Option<std::path::PathBuf> {
    let mut candidates: Vec<std::path::PathBuf> = Vec::new();
    if let Some(p) = std::env::var_os("CELL_PLOT_FONT") {
        candidates.push(p.into());
    }
    if let Ok(o) = std::process::Command::new("fc-match")
        .args(["--format=%{file}", "sans-serif"])
        .output()
    {
        let p = String::from_utf8_lossy(&o.stdout).trim().to_string();
        if o.status.success() && (p.ends_with(".ttf") || p.ends_with(".otf")) {
            candidates.push(p.into());
        }
    }
    candidates.extend(FONT_FILES.iter().map(std::path::PathBuf::from));
    candidates.into_iter().find(|p| p.is_file())
}

/// Registers the plot font once per process.
fn ensure_font() -> Result<()> {
    static FONT_READY: std::sync::OnceLock<std::result::Result<(), String>> =
        std::sync::OnceLock::new();
    FONT_READY
        .get_or_init(|| {
            let path = font_file().ok_or_else(|| {
                format!(
                    "no TrueType font found (tried $CELL_PLOT_FONT, fc-match, {})",
                    FONT_FILES.join(", ")
                )
            })?;
            let bytes = std::fs::read(&path)
                .map_err(|e| format!("reading font {}: {e}", path.display()))?;
            // Registered fonts must live for the whole process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font(FONT, FontStyle::Normal, bytes)
                .map_err(|_| format!("{} is not a usable font", path.display()))
        })
        .clone()
        .map_err(|e| anyhow!("plotting: {e}"))
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plotting: {e}")
}

/// The colour of series `i`: the first (the reference, by convention) black.
fn color(i: usize) -> RGBColor {
    const C: [RGBColor; 8] = [
        RGBColor(0, 0, 0),
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(23, 190, 207),
        RGBColor(140, 86, 75),
    ];
    C[i % C.len()]
}

/// The reference (first series) is drawn wider, so that it shows around runs
/// that follow it closely.
fn width(i: usize) -> u32 {
    if i == 0 {
        3
    } else {
        1
    }
}

fn stride(n: usize) -> usize {
    n.div_ceil(MAX_POINTS).max(1)
}

fn thin<T: Copy>(v: &[T]) -> Vec<T> {
    v.iter().step_by(stride(v.len())).copied().collect()
}

/// [min, max] of finite values, widened so that the range is never empty.
fn span(values: impl Iterator<Item = f64>) -> Option<(f64, f64)> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        });
    if !lo.is_finite() {
        return None;
    }
    let pad = ((hi - lo) * 0.05).max(1e-9 * lo.abs().max(1.0));
    Some((lo - pad, hi + pad))
}

fn prepare(out: &Path) -> Result<()> {
    ensure_font()?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

/// Polylines of points, already in drawing units, split where a point is not finite.
type Runs = Vec<Vec<(f64, f64, f64)>>;

fn runs(
    points: &[[f64; 3]],
    scale: f64,
    origin: [f64; 3],
    keep: impl Fn(&[f64; 3]) -> bool,
) -> Runs {
    let mut out: Runs = Vec::new();
    let mut cur = Vec::new();
    for p in thin(points) {
        if p.iter().all(|v| v.is_finite()) && keep(&p) {
            cur.push((
                (p[0] - origin[0]) * scale,
                (p[1] - origin[1]) * scale,
                (p[2] - origin[2]) * scale,
            ));
        } else if !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// Reference and runs in 3-D: `series` = (label, points [m]); drawn in mm.
/// By convention the first series is the reference (black).
pub fn path_3d(out: &Path, title: &str, series: &[(&str, &[[f64; 3]])]) -> Result<()> {
    let drawn: Vec<(&str, Runs)> = series
        .iter()
        .map(|(n, p)| (*n, runs(p, 1e3, [0.0; 3], |_| true)))
        .collect();
    draw_paths(out, title, "mm", &drawn, true)
}

/// A magnified detail of `path_3d`: only what lies within `half_width_m` of
/// `center_m` (a cube), drawn in um relative to the centre, so that errors of
/// a few um become visible on a path of centimetres. Each axis is scaled to
/// what is inside (not one scale for all), so that the deviation across the
/// path is as visible as the run along it.
pub fn path_3d_detail(
    out: &Path,
    title: &str,
    series: &[(&str, &[[f64; 3]])],
    center_m: [f64; 3],
    half_width_m: f64,
) -> Result<()> {
    if !(half_width_m.is_finite() && half_width_m > 0.0) {
        bail!("plotting {title}: the detail half-width must be > 0 m, not {half_width_m}");
    }
    let inside = |p: &[f64; 3]| (0..3).all(|i| (p[i] - center_m[i]).abs() <= half_width_m);
    let drawn: Vec<(&str, Runs)> = series
        .iter()
        .map(|(n, p)| (*n, runs(p, 1e6, center_m, inside)))
        .collect();
    draw_paths(out, title, "um from centre", &drawn, false)
}

fn draw_paths(
    out: &Path,
    title: &str,
    unit: &str,
    series: &[(&str, Runs)],
    equal_scale: bool,
) -> Result<()> {
    let [x, y, z] = path_ranges(title, series, equal_scale)?;
    prepare(out)?;
    let root = BitMapBackend::new(out, (1400, 1400)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let root = root.titled(title, (FONT, 28)).map_err(err)?;
    let areas = root.split_evenly((2, 2));
    draw_3d(&areas[0], unit, series, [x, y, z])?;
    let views: [View; 3] = [
        ("top view x-y", 0, 1, x, y),
        ("side view x-z", 0, 2, x, z),
        ("side view y-z", 1, 2, y, z),
    ];
    for (area, view) in areas[1..].iter().zip(views) {
        draw_view(area, view, unit, series)?;
    }
    root.present()
        .map_err(err)
        .with_context(|| format!("writing {}", out.display()))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// (caption, horizontal axis, vertical axis, their ranges)
type View<'a> = (&'a str, usize, usize, (f64, f64), (f64, f64));

/// The x, y and z ranges `series` is drawn in.
fn path_ranges(title: &str, series: &[(&str, Runs)], equal_scale: bool) -> Result<[(f64, f64); 3]> {
    let all = || series.iter().flat_map(|(_, r)| r.iter().flatten());
    let (Some(x), Some(y), Some(z)) = (
        span(all().map(|p| p.0)),
        span(all().map(|p| p.1)),
        span(all().map(|p| p.2)),
    ) else {
        bail!("plotting {title}: no finite point to draw");
    };
    if !equal_scale {
        return Ok([x, y, z]);
    }
    // One scale for all axes: the widest span, centred on each axis.
    let half = [x, y, z]
        .iter()
        .map(|(l, h)| (h - l) / 2.0)
        .fold(0.0, f64::max);
    let c = |(l, h): (f64, f64)| (l + h) / 2.0;
    Ok([
        (c(x) - half, c(x) + half),
        (c(y) - half, c(y) + half),
        (c(z) - half, c(z) + half),
    ])
}

/// The 3-D view, with the legend.
fn draw_3d(
    area: &Area,
    unit: &str,
    series: &[(&str, Runs)],
    [x, y, z]: [(f64, f64); 3],
) -> Result<()> {
    // plotters' vertical axis is its y, so the cell's z goes there.
    let mut chart = ChartBuilder::on(area)
        .caption(format!("3-D (x, y, z up) [{unit}]"), (FONT, 20))
        .margin(20)
        .build_cartesian_3d(x.0..x.1, z.0..z.1, y.0..y.1)
        .map_err(err)?;
    chart.with_projection(|mut p| {
        p.yaw = 0.6;
        p.pitch = 0.35;
        p.scale = 0.8;
        p.into_matrix()
    });
    chart
        .configure_axes()
        .light_grid_style(BLACK.mix(0.08))
        .max_light_lines(4)
        .draw()
        .map_err(err)?;
    for (i, (name, rs)) in series.iter().enumerate() {
        let col = color(i);
        for (k, r) in rs.iter().enumerate() {
            let s = chart
                .draw_series(LineSeries::new(
                    r.iter().map(|p| (p.0, p.2, p.1)),
                    col.stroke_width(width(i)),
                ))
                .map_err(err)?;
            if k == 0 {
                s.label(*name).legend(move |(a, b)| {
                    PathElement::new(vec![(a, b), (a + 18, b)], col.stroke_width(2))
                });
            }
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    Ok(())
}

/// One projection of the paths.
fn draw_view(area: &Area, view: View, unit: &str, series: &[(&str, Runs)]) -> Result<()> {
    let (name, a, b, ra, rb) = view;
    let axis = ["x", "y", "z"];
    let mut chart = ChartBuilder::on(area)
        .caption(name, (FONT, 20))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(ra.0..ra.1, rb.0..rb.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(format!("{} [{unit}]", axis[a]))
        .y_desc(format!("{} [{unit}]", axis[b]))
        .light_line_style(BLACK.mix(0.05))
        .draw()
        .map_err(err)?;
    let pick = |p: &(f64, f64, f64), i: usize| [p.0, p.1, p.2][i];
    for (i, (_, rs)) in series.iter().enumerate() {
        for r in rs {
            chart
                .draw_series(LineSeries::new(
                    r.iter().map(|p| (pick(p, a), pick(p, b))),
                    color(i).stroke_width(width(i)),
                ))
                .map_err(err)?;
        }
    }
    Ok(())
}

/// Lines against time: `series` = (label, t [s], y), y in `y_label`'s unit.
pub fn lines_vs_time(
    out: &Path,
    title: &str,
    y_label: &str,
    series: &[(&str, &[f64], &[f64])],
) -> Result<()> {
    let pts: Vec<(&str, Vec<(f64, f64)>)> = series
        .iter()
        .map(|(n, t, y)| {
            let n_pts = t.len().min(y.len());
            let s = stride(n_pts);
            let v = (0..n_pts)
                .step_by(s)
                .map(|i| (t[i], y[i]))
                .filter(|(a, b)| a.is_finite() && b.is_finite())
                .collect();
            (*n, v)
        })
        .collect();
    let all = || pts.iter().flat_map(|(_, v)| v.iter());
    let (Some(tr), Some(yr)) = (span(all().map(|p| p.0)), span(all().map(|p| p.1))) else {
        bail!("plotting {title}: no finite point to draw");
    };
    prepare(out)?;
    let root = BitMapBackend::new(out, (1400, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FONT, 26))
        .margin(20)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(tr.0..tr.1, yr.0..yr.1)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc(y_label)
        .light_line_style(BLACK.mix(0.05))
        .draw()
        .map_err(err)?;
    for (i, (name, v)) in pts.iter().enumerate() {
        let col = color(i + 1);
        chart
            .draw_series(LineSeries::new(v.iter().copied(), col.stroke_width(1)))
            .map_err(err)?
            .label(*name)
            .legend(move |(a, b)| PathElement::new(vec![(a, b), (a + 18, b)], col.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(err)?;
    root.present()
        .map_err(err)
        .with_context(|| format!("writing {}", out.display()))
}

/// Contour error against time: `series` = (label, t [s], e [m]); drawn in um.
pub fn error_vs_time(out: &Path, title: &str, series: &[(&str, &[f64], &[f64])]) -> Result<()> {
    let um: Vec<Vec<f64>> = series
        .iter()
        .map(|(_, _, e)| e.iter().map(|v| v * 1e6).collect())
        .collect();
    let s: Vec<(&str, &[f64], &[f64])> = series
        .iter()
        .zip(&um)
        .map(|((n, t, _), e)| (*n, *t, e.as_slice()))
        .collect();
    lines_vs_time(out, title, "contour error [um]", &s)
}

/// Histogram of `values` (in `x_label`'s unit) over `bins` bins, counts on a
/// log scale so that rare outliers (overruns) stay visible.
pub fn histogram(
    out: &Path,
    title: &str,
    x_label: &str,
    values: &[f64],
    bins: usize,
) -> Result<()> {
    let v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    let Some((lo, hi)) = span(v.iter().copied()) else {
        bail!("plotting {title}: no finite value to draw");
    };
    let bins = bins.clamp(1, 10_000);
    let w = (hi - lo) / bins as f64;
    let mut counts = vec![0u64; bins];
    for x in &v {
        counts[(((x - lo) / w) as usize).min(bins - 1)] += 1;
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    prepare(out)?;
    let root = BitMapBackend::new(out, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FONT, 26))
        .margin(20)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(lo..hi, (0.5f64..top * 2.0).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("count")
        .light_line_style(BLACK.mix(0.05))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(i, c)| {
                    let x0 = lo + i as f64 * w;
                    Rectangle::new([(x0, 0.5), (x0 + w, *c as f64)], color(2).filled())
                }),
        )
        .map_err(err)?;
    root.present()
        .map_err(err)
        .with_context(|| format!("writing {}", out.display()))
}

/// Counts per labelled bucket as bars, on a log scale (the rare buckets
/// are the ones that matter).
pub fn bars(
    out: &Path,
    title: &str,
    x_label: &str,
    labels: &[String],
    counts: &[u64],
) -> Result<()> {
    if labels.len() != counts.len() || counts.is_empty() {
        bail!(
            "plotting {title}: {} labels for {} counts",
            labels.len(),
            counts.len()
        );
    }
    let top = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    prepare(out)?;
    let root = BitMapBackend::new(out, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let n = counts.len();
    let mut chart = ChartBuilder::on(&root)
        .caption(title, (FONT, 26))
        .margin(20)
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d((0..n).into_segmented(), (0.5f64..top * 2.0).log_scale())
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("count")
        .x_labels(n)
        .x_label_formatter(&|v| match v {
            SegmentValue::CenterOf(i) => labels.get(*i).cloned().unwrap_or_default(),
            _ => String::new(),
        })
        .light_line_style(BLACK.mix(0.05))
        .draw()
        .map_err(err)?;
    chart
        .draw_series(
            counts
                .iter()
                .enumerate()
                .filter(|(_, c)| **c > 0)
                .map(|(i, c)| {
                    Rectangle::new(
                        [
                            (SegmentValue::Exact(i), 0.5),
                            (SegmentValue::Exact(i + 1), *c as f64),
                        ],
                        color(2).filled(),
                    )
                }),
        )
        .map_err(err)?;
    root.present()
        .map_err(err)
        .with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn helix(n: usize, phase: f64) -> Vec<[f64; 3]> {
        (0..n)
            .map(|i| {
                let a = i as f64 / n as f64 * std::f64::consts::TAU * 2.0 + phase;
                [0.02 * a.cos(), 0.02 * a.sin(), -0.25 + 0.002 * a]
            })
            .collect()
    }

    #[test]
    fn plots_are_written() {
        let keep = std::env::var_os("CELL_LOGGER_KEEP");
        let dir = keep.clone().map_or_else(
            || std::env::temp_dir().join(format!("cell-logger-plots-{}", std::process::id())),
            Into::into,
        );
        let r = helix(50_000, 0.0);
        let m = helix(50_000, 0.001);
        path_3d(
            &dir.join("p.png"),
            "helix",
            &[("reference", &r), ("run", &m)],
        )
        .unwrap();
        path_3d_detail(
            &dir.join("d.png"),
            "detail",
            &[("reference", &r), ("run", &m)],
            r[100],
            200e-6,
        )
        .unwrap();
        let t: Vec<f64> = (0..30_000).map(|i| i as f64 * 5e-5).collect();
        let e: Vec<f64> = t.iter().map(|t| 5e-6 + 1e-4 * (-t / 0.1).exp()).collect();
        error_vs_time(&dir.join("e.png"), "error", &[("ijc", &t, &e)]).unwrap();
        histogram(
            &dir.join("h.png"),
            "period",
            "period [us]",
            &[50.0, 50.1, 49.9, 75.0],
            50,
        )
        .unwrap();
        let labels: Vec<String> = ["<1", "<10", ">=10"].map(String::from).to_vec();
        bars(&dir.join("b.png"), "lateness", "us", &labels, &[900, 0, 3]).unwrap();
        for f in ["p.png", "d.png", "e.png", "h.png", "b.png"] {
            let len = std::fs::metadata(dir.join(f)).unwrap().len();
            assert!(len > 5_000, "{f} is only {len} bytes");
        }
        if keep.is_none() {
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn nothing_to_draw_is_an_error_not_a_panic() {
        let dir = std::env::temp_dir().join(format!("cell-logger-empty-{}", std::process::id()));
        let empty: Vec<[f64; 3]> = Vec::new();
        assert!(path_3d(&dir.join("a.png"), "x", &[]).is_err());
        assert!(path_3d(&dir.join("a.png"), "x", &[("r", &empty)]).is_err());
        assert!(path_3d(&dir.join("a.png"), "x", &[("r", &[[f64::NAN; 3]])]).is_err());
        assert!(path_3d_detail(
            &dir.join("a.png"),
            "x",
            &[("r", &[[0.0; 3]])],
            [1.0; 3],
            1e-6
        )
        .is_err());
        assert!(path_3d_detail(
            &dir.join("a.png"),
            "x",
            &[("r", &[[0.0; 3]])],
            [0.0; 3],
            0.0
        )
        .is_err());
        assert!(error_vs_time(&dir.join("a.png"), "x", &[("e", &[], &[])]).is_err());
        assert!(histogram(&dir.join("a.png"), "x", "x", &[], 10).is_err());
        assert!(bars(&dir.join("a.png"), "x", "x", &["a".into()], &[]).is_err());
        // A single point is drawable (the range is widened, not empty).
        path_3d(&dir.join("one.png"), "x", &[("r", &[[0.0, 0.0, -0.25]])]).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }
}
