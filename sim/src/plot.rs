//! PNG plots: stacked panels of time series (position tracking, force
//! tracking as in the paper's Figs 8-11) and x-y loops (hysteresis).
//! Fonts are embedded (DejaVu), so plotting needs nothing from the system.
//!
//! What a reader of a paper expects, and what the pure functions below
//! make sure of: every curve stays inside its panel ([`clip_polyline`]),
//! panels that share an x quantity share its range ([`shared_x_ranges`]),
//! a legend never covers data ([`legend_corner`], else a band above the
//! panel), references are dashed and drawn on top, a state panel is
//! labelled with the state names ([`state_label`]), and no tick reads
//! "-0" ([`TickFormat`]).

use plotters::coord::ranged1d::Ranged;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use std::path::Path;
use std::sync::Once;

/// What a curve is to the reader.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// A measured or computed trace: solid, drawn first.
    Data,
    /// What the data should follow: dashed, dark, drawn on top so that the
    /// data cannot hide it.
    Reference,
}

/// One curve: a label and its (x, y) points, in drawing order.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub role: Role,
}

impl Series {
    /// A data trace; non-finite points are dropped.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points: points
                .into_iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect(),
            role: Role::Data,
        }
    }

    /// A reference trace (dashed, on top).
    pub fn reference(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            role: Role::Reference,
            ..Series::new(label, points)
        }
    }
}

/// One chart of a figure.
pub struct Panel {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// How a panel's y range is chosen.
#[derive(Debug, Clone, PartialEq)]
pub enum YAxis {
    /// The data's whole range.
    Full,
    /// The range of the central 99 % of the samples, widened by a quarter,
    /// when a few spikes would otherwise flatten the rest (the sliding
    /// variable at engagement). Samples beyond are drawn on the panel's
    /// edge and counted in its title.
    Robust,
    /// Integer codes with names, ticks only at the codes: (code, name).
    States(&'static [(i64, &'static str)]),
}

/// The server states of a record's `state` column.
pub const SERVER_STATES: &[(i64, &str)] = &[(0, "idle"), (1, "engaged"), (2, "hold")];

/// A panel and how its y axis is chosen.
pub struct Chart {
    pub panel: Panel,
    pub y_axis: YAxis,
}

impl Panel {
    pub fn with_y_axis(self, y_axis: YAxis) -> Chart {
        Chart {
            panel: self,
            y_axis,
        }
    }
}

impl From<Panel> for Chart {
    fn from(panel: Panel) -> Self {
        panel.with_y_axis(YAxis::Full)
    }
}

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(127, 127, 127),
];

/// References: black first, then colours no data trace uses.
const REFERENCE_COLORS: [RGBColor; 3] = [
    RGBColor(0, 0, 0),
    RGBColor(255, 127, 14),
    RGBColor(227, 119, 194),
];

/// Most points kept per curve: a min/max envelope per bucket keeps peaks (a
/// puncture's force spike) that plain subsampling would drop.
const MAX_POINTS: usize = 6000;

/// Tick labels asked of plotters on each axis.
const X_TICKS: usize = 11;
const Y_TICKS: usize = 6;

/// Share of the samples left outside a [`YAxis::Robust`] range's core, at
/// each end.
const ROBUST_TAIL: f64 = 0.005;

const LEGEND_FONT_PX: u32 = 14;
const LEGEND_ROW_PX: i32 = 18;
const LEGEND_PAD_PX: i32 = 6;
const LEGEND_SAMPLE_PX: i32 = 26;
/// Gap between the legend box and the plot's border [px].
const LEGEND_MARGIN_PX: i32 = 8;
/// Data closer than this to the legend box counts as under it [px]: the
/// line width and a little air.
const LEGEND_CLEARANCE_PX: f64 = 3.0;

/// How an axis prints its ticks: the fewest decimals that print every tick
/// exactly, scientific notation for very large or very small values, and
/// never a "-0" (a tick at zero computed as -1e-17).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickFormat {
    decimals: usize,
    scientific: bool,
    /// Spacing of the ticks: a value a millionth of it is a zero.
    step: f64,
}

/// The ticks plotters draws on [lo, hi] when asked for `n` labels.
pub fn tick_values(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) {
        return Vec::new();
    }
    RangedCoordf64::from(lo.min(hi)..lo.max(hi)).key_points(n)
}

impl TickFormat {
    /// The format for the ticks plotters draws on [lo, hi] asked for `n`.
    pub fn for_range(lo: f64, hi: f64, n: usize) -> Self {
        Self::for_ticks(&tick_values(lo, hi, n))
    }

    pub fn for_ticks(ticks: &[f64]) -> Self {
        let max_abs = ticks.iter().fold(0.0f64, |m, t| m.max(t.abs()));
        let step = ticks
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .filter(|d| *d > 0.0)
            .fold(f64::INFINITY, f64::min);
        let step = if step.is_finite() {
            step
        } else if max_abs > 0.0 {
            max_abs
        } else {
            1.0
        };
        let scientific = max_abs >= 1e5 || (max_abs > 0.0 && max_abs < 1e-3);
        // A thousandth of a step: what "prints exactly" allows for the
        // binary representation of 0.1 and its kind.
        let tolerance = step * 1e-3;
        let decimals = (0..=15)
            .find(|&d| {
                let f = TickFormat {
                    decimals: d,
                    scientific,
                    step,
                };
                ticks.iter().all(|&t| {
                    f.raw(t)
                        .parse::<f64>()
                        .is_ok_and(|p| (p - t).abs() <= tolerance)
                })
            })
            .unwrap_or(15);
        TickFormat {
            decimals,
            scientific,
            step,
        }
    }

    fn raw(&self, v: f64) -> String {
        if self.scientific {
            format!("{:.*e}", self.decimals, v)
        } else {
            format!("{:.*}", self.decimals, v)
        }
    }

    /// The label of tick `v`.
    pub fn format(&self, v: f64) -> String {
        let v = if v.abs() < 1e-6 * self.step { 0.0 } else { v };
        let s = self.raw(v);
        let mantissa = s.split('e').next().unwrap_or("");
        if !mantissa.bytes().any(|b| (b'1'..=b'9').contains(&b)) {
            // Zero, however it was computed or rounded: "-0.0" reads as a
            // sign the data does not have.
            return if self.scientific {
                "0".into()
            } else {
                format!("{:.*}", self.decimals, 0.0)
            };
        }
        s
    }
}

/// The label of a state axis at `v`: the state's name at its code, nothing
/// between codes; a code without a name prints as its number.
pub fn state_label(v: f64, states: &[(i64, &str)]) -> String {
    let code = v.round();
    if (v - code).abs() > 1e-6 {
        return String::new();
    }
    let code = code as i64;
    states
        .iter()
        .find(|(c, _)| *c == code)
        .map_or_else(|| code.to_string(), |(_, name)| (*name).to_string())
}

/// [lo, hi] widened by `frac` of its span at each end; a point becomes a
/// span around it so that the ticks do not all print the same number.
fn padded(lo: f64, hi: f64, frac: f64) -> (f64, f64) {
    // No data (lo = inf, hi = -inf) or a NaN: a unit range.
    if lo
        .partial_cmp(&hi)
        .is_none_or(|o| o == std::cmp::Ordering::Greater)
    {
        return (0.0, 1.0);
    }
    let span = hi - lo;
    if span <= 1e-9 * lo.abs().max(hi.abs()) || span == 0.0 {
        let mid = 0.5 * (lo + hi);
        let half = if mid == 0.0 { 1.0 } else { 0.05 * mid.abs() };
        return (mid - half, mid + half);
    }
    (lo - frac * span, hi + frac * span)
}

/// The x range of each panel: panels with the same x label (one quantity,
/// such as time) share the union of their data's ranges, so that the
/// panels of a figure line up. Time series (x never decreasing) fill the
/// range; an x-y loop gets a margin.
pub fn shared_x_ranges(panels: &[&Panel]) -> Vec<(f64, f64)> {
    panels
        .iter()
        .map(|p| {
            let group = panels.iter().filter(|q| q.x_label == p.x_label);
            let (mut lo, mut hi, mut monotonic) = (f64::INFINITY, f64::NEG_INFINITY, true);
            for s in group.flat_map(|q| q.series.iter()) {
                monotonic &= s.points.windows(2).all(|w| w[0].0 <= w[1].0);
                for &(x, _) in &s.points {
                    lo = lo.min(x);
                    hi = hi.max(x);
                }
            }
            if monotonic {
                snapped(padded(lo, hi, 0.0))
            } else {
                padded(lo, hi, 0.03)
            }
        })
        .collect()
}

/// A time range widened to the tick just beyond an end when that tick is
/// within 2 % of the span: a 10 s run whose last sample is at 9.9999 s
/// ends at the tick "10", not short of it.
fn snapped((lo, hi): (f64, f64)) -> (f64, f64) {
    let ticks = tick_values(lo, hi, X_TICKS);
    let step = match ticks.as_slice() {
        [a, b, ..] => b - a,
        _ => return (lo, hi),
    };
    let near = 0.02 * (hi - lo);
    let below = (lo / step).floor() * step;
    let above = (hi / step).ceil() * step;
    (
        if lo - below <= near { below } else { lo },
        if above - hi <= near { above } else { hi },
    )
}

/// A panel's y range, and how many of its samples lie beyond it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct YRange {
    pub lo: f64,
    pub hi: f64,
    /// Samples outside [lo, hi], drawn on the edge (only [`YAxis::Robust`]).
    pub beyond: usize,
    /// Samples of the panel.
    pub total: usize,
    pub clipped_below: bool,
    pub clipped_above: bool,
}

/// The y range of a panel's series under `axis`.
pub fn y_range(series: &[Series], axis: &YAxis) -> YRange {
    let mut ys: Vec<f64> = series
        .iter()
        .flat_map(|s| s.points.iter().map(|p| p.1))
        .collect();
    let total = ys.len();
    let (min, max) = ys
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &y| {
            (a.min(y), b.max(y))
        });
    let full = |(lo, hi): (f64, f64)| YRange {
        lo,
        hi,
        beyond: 0,
        total,
        clipped_below: false,
        clipped_above: false,
    };
    match axis {
        YAxis::Full => full(padded(min, max, 0.05)),
        YAxis::States(states) => {
            let codes = states.iter().map(|s| s.0 as f64);
            let lo = codes.clone().fold(min, f64::min);
            let hi = codes.fold(max, f64::max);
            if lo > hi {
                return full((-0.5, 0.5));
            }
            full((lo.round() - 0.5, hi.round() + 0.5))
        }
        YAxis::Robust => {
            if total == 0 {
                return full(padded(min, max, 0.05));
            }
            ys.sort_unstable_by(f64::total_cmp);
            let q = |p: f64| ys[((total - 1) as f64 * p).round() as usize];
            let (a, b) = (q(ROBUST_TAIL), q(1.0 - ROBUST_TAIL));
            let core = b - a;
            // Nothing to gain (no spikes worth the name), or nothing to
            // scale by: the whole range.
            if core <= 0.0 || (min >= a - 0.5 * core && max <= b + 0.5 * core) {
                return full(padded(min, max, 0.05));
            }
            let (lo_cut, hi_cut) = (a - 0.25 * core, b + 0.25 * core);
            let clipped_below = min < lo_cut;
            let clipped_above = max > hi_cut;
            let (plo, phi) = padded(min, max, 0.05);
            let lo = if clipped_below { lo_cut } else { plo };
            let hi = if clipped_above { hi_cut } else { phi };
            YRange {
                lo,
                hi,
                beyond: ys.iter().filter(|&&y| y < lo || y > hi).count(),
                total,
                clipped_below,
                clipped_above,
            }
        }
    }
}

/// The polyline as drawn inside the box [x0, x1] x [y0, y1]: a point on
/// each crossing of the border, then every point clamped, so that what
/// lies inside is exact and an excursion runs along the edge it left by.
pub fn clip_polyline(points: &[(f64, f64)], x: (f64, f64), y: (f64, f64)) -> Vec<(f64, f64)> {
    let clamp = |p: (f64, f64)| (p.0.clamp(x.0, x.1), p.1.clamp(y.0, y.1));
    let mut out = Vec::with_capacity(points.len() + 8);
    for (i, &p) in points.iter().enumerate() {
        if i > 0 {
            let a = points[i - 1];
            let mut ts: Vec<f64> = Vec::new();
            for (from, to, edge) in [
                (a.0, p.0, x.0),
                (a.0, p.0, x.1),
                (a.1, p.1, y.0),
                (a.1, p.1, y.1),
            ] {
                if from != to {
                    let t = (edge - from) / (to - from);
                    if t > 0.0 && t < 1.0 {
                        ts.push(t);
                    }
                }
            }
            ts.sort_unstable_by(f64::total_cmp);
            for t in ts {
                out.push(clamp((a.0 + t * (p.0 - a.0), a.1 + t * (p.1 - a.1))));
            }
        }
        out.push(clamp(p));
    }
    out
}

/// The corner of the plot area a legend goes in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Corner {
    UpperRight,
    UpperLeft,
    LowerRight,
    LowerLeft,
}

/// Tried in this order: the upper right is where a reader looks first.
const CORNERS: [Corner; 4] = [
    Corner::UpperRight,
    Corner::UpperLeft,
    Corner::LowerRight,
    Corner::LowerLeft,
];

/// The legend's box in the plot area's pixels, (left, top, right, bottom),
/// y down.
pub fn legend_box(corner: Corner, plot_px: (f64, f64), box_px: (f64, f64)) -> [f64; 4] {
    let m = f64::from(LEGEND_MARGIN_PX);
    let (left, top) = match corner {
        Corner::UpperRight => (plot_px.0 - m - box_px.0, m),
        Corner::UpperLeft => (m, m),
        Corner::LowerRight => (plot_px.0 - m - box_px.0, plot_px.1 - m - box_px.1),
        Corner::LowerLeft => (m, plot_px.1 - m - box_px.1),
    };
    [left, top, left + box_px.0, top + box_px.1]
}

/// Does the segment a-b come within the rectangle r (left, top, right,
/// bottom)? Liang-Barsky: the part of the segment inside r, if any.
fn segment_hits(a: (f64, f64), b: (f64, f64), r: [f64; 4]) -> bool {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, a.0 - r[0]),
        (dx, r[2] - a.0),
        (-dy, a.1 - r[1]),
        (dy, r[3] - a.1),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return false;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    t0 <= t1
}

/// The first corner (upper right, upper left, lower right, lower left)
/// where a legend of `box_px` covers no part of any curve, the curves in
/// the plot area's pixels (y down); `None` when every corner has data.
pub fn legend_corner(
    curves_px: &[Vec<(f64, f64)>],
    plot_px: (f64, f64),
    box_px: (f64, f64),
) -> Option<Corner> {
    if box_px.0 + 2.0 * f64::from(LEGEND_MARGIN_PX) > plot_px.0
        || box_px.1 + 2.0 * f64::from(LEGEND_MARGIN_PX) > plot_px.1
    {
        return None;
    }
    CORNERS.into_iter().find(|&c| {
        let b = legend_box(c, plot_px, box_px);
        let c = LEGEND_CLEARANCE_PX;
        let r = [b[0] - c, b[1] - c, b[2] + c, b[3] + c];
        !curves_px.iter().any(|curve| match curve.as_slice() {
            [p] => segment_hits(*p, *p, r),
            pts => pts.windows(2).any(|w| segment_hits(w[0], w[1], r)),
        })
    })
}

/// Entries per row of a legend band `avail_px` wide, entries `widths_px`
/// wide: as many as fit, in order, at least one per row.
pub fn band_rows(widths_px: &[f64], avail_px: f64) -> Vec<Vec<usize>> {
    let mut rows: Vec<Vec<usize>> = Vec::new();
    let mut used = 0.0;
    for (i, &w) in widths_px.iter().enumerate() {
        match rows.last_mut() {
            Some(row) if used + w <= avail_px => row.push(i),
            _ => {
                rows.push(vec![i]);
                used = 0.0;
            }
        }
        used += w;
    }
    rows
}

/// A piecewise constant signal (a state code) as stairs: the value holds
/// until the sample that changes it.
fn steps(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut out: Vec<(f64, f64)> = Vec::new();
    for &(x, y) in points {
        match out.last() {
            None => out.push((x, y)),
            Some(&(_, prev)) if prev != y => {
                out.push((x, prev));
                out.push((x, y));
            }
            Some(_) => {}
        }
    }
    if let (Some(&(x_end, _)), Some(&(x_last, y_last))) = (points.last(), out.last()) {
        if x_end != x_last {
            out.push((x_end, y_last));
        }
    }
    out
}

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // The embedded font is valid; if registering failed we would only lose text.
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

/// Keep at most MAX_POINTS: for each bucket, the first, min and max points.
fn decimate(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    if points.len() <= MAX_POINTS {
        return points.to_vec();
    }
    let bucket = points.len().div_ceil(MAX_POINTS / 3);
    let mut out = Vec::with_capacity(MAX_POINTS + 3);
    for chunk in points.chunks(bucket) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[lo].1 {
                lo = i;
            }
            if p.1 > chunk[hi].1 {
                hi = i;
            }
        }
        let mut idx = [0, lo, hi];
        idx.sort_unstable();
        for i in idx {
            if out.last() != Some(&chunk[i]) {
                out.push(chunk[i]);
            }
        }
    }
    out
}

/// Draw panels stacked vertically into one PNG (indexed colour, so that a
/// figure of noisy signals stays a few hundred KB). Every y axis spans its
/// data ([`YAxis::Full`]); see [`plot_charts`] for the others.
pub fn plot_panels(path: &Path, title: &str, panels: &[Panel]) -> anyhow::Result<()> {
    const FULL: YAxis = YAxis::Full;
    let charts: Vec<(&Panel, &YAxis)> = panels.iter().map(|p| (p, &FULL)).collect();
    render(path, title, &charts)
}

/// [`plot_panels`] with a choice of y axis per panel.
pub fn plot_charts(path: &Path, title: &str, charts: &[Chart]) -> anyhow::Result<()> {
    let charts: Vec<(&Panel, &YAxis)> = charts.iter().map(|c| (&c.panel, &c.y_axis)).collect();
    render(path, title, &charts)
}

fn render(path: &Path, title: &str, charts: &[(&Panel, &YAxis)]) -> anyhow::Result<()> {
    const WIDTH: u32 = 1100;
    let height = 60 + 320 * charts.len() as u32;
    let mut rgb = vec![0u8; (WIDTH * height * 3) as usize];
    draw_panels(&mut rgb, (WIDTH, height), title, charts)?;
    write_indexed_png(path, WIDTH, height, &rgb)
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

/// A panel's plot area in the image's pixels: columns, rows.
type PixelBox = (std::ops::Range<i32>, std::ops::Range<i32>);

/// Draw the panels into `rgb`; returns each panel's plot area.
fn draw_panels(
    rgb: &mut [u8],
    size: (u32, u32),
    title: &str,
    charts: &[(&Panel, &YAxis)],
) -> anyhow::Result<Vec<PixelBox>> {
    fonts();
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(plot_err)?;
    let areas = root.split_evenly((charts.len().max(1), 1));
    let panels: Vec<&Panel> = charts.iter().map(|c| c.0).collect();
    let x_ranges = shared_x_ranges(&panels);
    let mut boxes = Vec::with_capacity(charts.len());
    for (((panel, axis), area), x) in charts.iter().zip(areas.iter()).zip(x_ranges) {
        boxes.push(draw_panel(area, panel, axis, x)?);
    }
    root.present().map_err(plot_err)?;
    Ok(boxes)
}

/// A curve ready to draw: its points inside the panel, colour and role.
struct Curve<'a> {
    label: &'a str,
    points: Vec<(f64, f64)>,
    color: RGBColor,
    role: Role,
}

fn draw_panel(area: &Area, panel: &Panel, axis: &YAxis, x: (f64, f64)) -> anyhow::Result<PixelBox> {
    let y = y_range(&panel.series, axis);
    let caption = if y.beyond > 0 {
        format!(
            "{} ({} of {} samples beyond the axis, drawn on its edge)",
            panel.title, y.beyond, y.total
        )
    } else {
        panel.title.clone()
    };
    let (cap, rest) = area.split_vertically(28);
    let cap_w = cap.dim_in_pixel().0 as i32;
    cap.draw(&Text::new(
        caption,
        (cap_w / 2, 4),
        TextStyle::from(("sans-serif", 18).into_font()).pos(Pos::new(HPos::Center, VPos::Top)),
    ))
    .map_err(plot_err)?;

    // Data first, in the caller's order; references last, on top.
    let (mut data_i, mut ref_i) = (0, 0);
    let mut curves: Vec<Curve> = Vec::new();
    for role in [Role::Data, Role::Reference] {
        for s in panel.series.iter().filter(|s| s.role == role) {
            let color = match role {
                Role::Data => {
                    data_i += 1;
                    COLORS[(data_i - 1) % COLORS.len()]
                }
                Role::Reference => {
                    ref_i += 1;
                    REFERENCE_COLORS[(ref_i - 1) % REFERENCE_COLORS.len()]
                }
            };
            let points = match axis {
                YAxis::States(_) => steps(&s.points),
                _ => decimate(&s.points),
            };
            curves.push(Curve {
                label: &s.label,
                points: clip_polyline(&points, x, (y.lo, y.hi)),
                color,
                role,
            });
        }
    }

    // One curve needs no legend: the panel's title and axis name it.
    let font = TextStyle::from(("sans-serif", LEGEND_FONT_PX).into_font());
    let text_w: Vec<f64> = curves
        .iter()
        .map(|c| {
            area.estimate_text_size(c.label, &font)
                .map_or(8.0 * c.label.len() as f64, |(w, _)| f64::from(w))
        })
        .collect();
    let legend = curves.len() > 1;
    let box_px = (
        f64::from(2 * LEGEND_PAD_PX + LEGEND_SAMPLE_PX + 6)
            + text_w.iter().fold(0.0f64, |m, &w| m.max(w)),
        f64::from(2 * LEGEND_PAD_PX + LEGEND_ROW_PX * curves.len() as i32),
    );
    let to_px = |dim: (u32, u32)| -> Vec<Vec<(f64, f64)>> {
        let (pw, ph) = (f64::from(dim.0), f64::from(dim.1));
        curves
            .iter()
            .map(|c| {
                c.points
                    .iter()
                    .map(|&(px, py)| {
                        (
                            (px - x.0) / (x.1 - x.0) * pw,
                            (y.hi - py) / (y.hi - y.lo) * ph,
                        )
                    })
                    .collect()
            })
            .collect()
    };
    let build = |on| build_chart(on, x, (y.lo, y.hi));
    let plot_dim = build(&rest)?.plotting_area().dim_in_pixel();
    let corner = if legend {
        legend_corner(
            &to_px(plot_dim),
            (f64::from(plot_dim.0), f64::from(plot_dim.1)),
            box_px,
        )
    } else {
        None
    };
    // No free corner: the legend goes in a band above the plot area.
    let entry_w: Vec<f64> = text_w
        .iter()
        .map(|w| w + f64::from(LEGEND_SAMPLE_PX + 6 + 18))
        .collect();
    let rows = if legend && corner.is_none() {
        band_rows(&entry_w, f64::from(plot_dim.0))
    } else {
        Vec::new()
    };
    let band_h = if rows.is_empty() {
        0
    } else {
        LEGEND_ROW_PX * rows.len() as i32 + 4
    };
    let (band, rest) = rest.split_vertically(band_h);
    let mut chart = build(&rest)?;

    let x_fmt = TickFormat::for_range(x.0, x.1, X_TICKS);
    let y_fmt = TickFormat::for_range(y.lo, y.hi, Y_TICKS);
    let y_ticks = match axis {
        YAxis::States(_) => ((y.hi - y.lo).round() as usize).max(1),
        _ => Y_TICKS,
    };
    let x_label = |v: &f64| x_fmt.format(*v);
    let y_label = |v: &f64| match axis {
        YAxis::States(states) => state_label(*v, states),
        _ => y_fmt.format(*v),
    };
    chart
        .configure_mesh()
        .x_labels(X_TICKS)
        .y_labels(y_ticks)
        .x_label_formatter(&x_label)
        .y_label_formatter(&y_label)
        .x_desc(panel.x_label.as_str())
        .y_desc(panel.y_label.as_str())
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(plot_err)?;
    // Data one pixel wide: plotters joins a wider path with mitres, and a
    // noise spike's mitre shot out of the panel. References two pixels
    // wide, each dash's segments drawn on their own, so no joins at all.
    let px = to_px(chart.plotting_area().dim_in_pixel());
    let plot = chart.plotting_area().strip_coord_spec();
    for (c, c_px) in curves.iter().zip(&px) {
        match c.role {
            // Stairs have no spikes to mitre: two pixels, segment by segment.
            Role::Data if matches!(axis, YAxis::States(_)) => draw_segments(&plot, c_px, c.color)?,
            Role::Data => chart
                .draw_series(LineSeries::new(
                    c.points.iter().copied(),
                    c.color.stroke_width(1),
                ))
                .map(|_| ())
                .map_err(plot_err)?,
            Role::Reference => draw_dashed(&plot, c_px, c.color)?,
        }
    }

    if let Some(corner) = corner {
        let b = legend_box(
            corner,
            (f64::from(plot_dim.0), f64::from(plot_dim.1)),
            box_px,
        );
        let (l, t) = (b[0] as i32, b[1] as i32);
        plot.draw(&Rectangle::new(
            [(l, t), (b[2] as i32, b[3] as i32)],
            WHITE.filled(),
        ))
        .map_err(plot_err)?;
        plot.draw(&Rectangle::new(
            [(l, t), (b[2] as i32, b[3] as i32)],
            BLACK.stroke_width(1),
        ))
        .map_err(plot_err)?;
        for (i, c) in curves.iter().enumerate() {
            let row_y = t + LEGEND_PAD_PX + LEGEND_ROW_PX * i as i32 + LEGEND_ROW_PX / 2;
            legend_entry(&plot, c, (l + LEGEND_PAD_PX, row_y), &font)?;
        }
    } else {
        // The band's entries start where the plot area does.
        let x0 = 12 + 80;
        for (r, row) in rows.iter().enumerate() {
            let row_y = LEGEND_ROW_PX * r as i32 + LEGEND_ROW_PX / 2 + 2;
            let mut at = x0;
            for &i in row {
                legend_entry(&band, &curves[i], (at, row_y), &font)?;
                at += entry_w[i] as i32;
            }
        }
    }
    Ok(chart.plotting_area().get_pixel_range())
}

/// Dash lengths of a reference [px].
const DASH_ON_PX: f64 = 8.0;
const DASH_OFF_PX: f64 = 5.0;

/// The dashes of a polyline (pixels): runs of `on` px along its length,
/// `off` px apart, each dash the polyline's own points and cut points.
pub fn dashes(points: &[(f64, f64)], on: f64, off: f64) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let (mut solid, mut left) = (true, on);
    let mut current: Vec<(f64, f64)> = points.first().map(|&p| vec![p]).unwrap_or_default();
    for w in points.windows(2) {
        let (mut a, b) = (w[0], w[1]);
        let mut d = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
        while d > left {
            let t = left / d;
            let cut = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
            if solid {
                current.push(cut);
                out.push(std::mem::take(&mut current));
            } else {
                current = vec![cut];
            }
            solid = !solid;
            d -= left;
            left = if solid { on } else { off };
            a = cut;
        }
        left -= d;
        if solid {
            current.push(b);
        }
    }
    if solid && current.len() > 1 {
        out.push(current);
    }
    out
}

/// A dashed line two pixels wide, in the plot area's pixels.
fn draw_dashed(area: &Area, points_px: &[(f64, f64)], color: RGBColor) -> anyhow::Result<()> {
    for dash in dashes(points_px, DASH_ON_PX, DASH_OFF_PX) {
        draw_segments(area, &dash, color)?;
    }
    Ok(())
}

/// A polyline two pixels wide, each segment on its own (no mitred joins).
fn draw_segments(area: &Area, points_px: &[(f64, f64)], color: RGBColor) -> anyhow::Result<()> {
    let r = |p: (f64, f64)| (p.0.round() as i32, p.1.round() as i32);
    for w in points_px.windows(2) {
        area.draw(&PathElement::new(
            vec![r(w[0]), r(w[1])],
            color.stroke_width(2),
        ))
        .map_err(plot_err)?;
    }
    Ok(())
}

type Chart2d<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

fn build_chart<'a, 'b>(
    on: &'a Area<'b>,
    x: (f64, f64),
    y: (f64, f64),
) -> anyhow::Result<Chart2d<'a, 'b>> {
    ChartBuilder::on(on)
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .build_cartesian_2d(x.0..x.1, y.0..y.1)
        .map_err(plot_err)
}

/// A legend entry: a sample of the line, then its label, left at `at.0`,
/// centred on `at.1`.
fn legend_entry(area: &Area, c: &Curve, at: (i32, i32), font: &TextStyle) -> anyhow::Result<()> {
    let (x, y) = at;
    let sample = [
        (f64::from(x), f64::from(y)),
        (f64::from(x + LEGEND_SAMPLE_PX), f64::from(y)),
    ];
    match c.role {
        Role::Data => area
            .draw(&PathElement::new(
                vec![(x, y), (x + LEGEND_SAMPLE_PX, y)],
                c.color.stroke_width(2),
            ))
            .map_err(plot_err)?,
        Role::Reference => draw_dashed(area, &sample, c.color)?,
    }
    area.draw(&Text::new(
        c.label.to_string(),
        (x + LEGEND_SAMPLE_PX + 6, y),
        font.pos(Pos::new(HPos::Left, VPos::Center)),
    ))
    .map_err(plot_err)?;
    Ok(())
}

/// Encode an RGB image as an 8-bit indexed PNG: the 256 most frequent
/// colours form the palette (a plot has a dozen plus the text's
/// anti-aliasing shades), any other pixel takes its nearest entry.
fn write_indexed_png(path: &Path, width: u32, height: u32, rgb: &[u8]) -> anyhow::Result<()> {
    use std::collections::HashMap;
    // Runs of one colour (the background, a line) are counted at once: a
    // hash per pixel was a third of writing a run's figures.
    let mut counts: HashMap<[u8; 3], u64> = HashMap::new();
    let mut run: Option<([u8; 3], u64)> = None;
    for px in rgb.chunks_exact(3) {
        let c = [px[0], px[1], px[2]];
        match &mut run {
            Some((rc, n)) if *rc == c => *n += 1,
            _ => {
                if let Some((rc, n)) = run {
                    *counts.entry(rc).or_insert(0) += n;
                }
                run = Some((c, 1));
            }
        }
    }
    if let Some((rc, n)) = run {
        *counts.entry(rc).or_insert(0) += n;
    }
    let mut by_count: Vec<([u8; 3], u64)> = counts.into_iter().collect();
    // Most frequent first; ties by colour, so the file is reproducible.
    by_count.sort_unstable_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    let palette: Vec<[u8; 3]> = by_count.iter().take(256).map(|c| c.0).collect();
    let mut index: HashMap<[u8; 3], u8> = HashMap::new();
    for (i, c) in palette.iter().enumerate() {
        index.insert(*c, i as u8);
    }
    let nearest = |c: [u8; 3]| -> u8 {
        let d = |p: &[u8; 3]| -> i32 {
            (0..3)
                .map(|k| (p[k] as i32 - c[k] as i32).pow(2))
                .sum::<i32>()
        };
        let mut best = 0;
        for (i, p) in palette.iter().enumerate() {
            if d(p) < d(&palette[best]) {
                best = i;
            }
        }
        best as u8
    };
    let mut indices = Vec::with_capacity((width * height) as usize);
    let mut last: Option<([u8; 3], u8)> = None;
    for px in rgb.chunks_exact(3) {
        let c = [px[0], px[1], px[2]];
        let i = match last {
            Some((lc, li)) if lc == c => li,
            _ => match index.get(&c) {
                Some(&i) => i,
                None => {
                    let i = nearest(c);
                    index.insert(c, i);
                    i
                }
            },
        };
        last = Some((c, i));
        indices.push(i);
    }
    let file = std::fs::File::create(path)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Indexed);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Best);
    enc.set_palette(palette.concat());
    let mut w = enc
        .write_header()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    w.write_image_data(&indices)
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    w.finish()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    Ok(())
}

fn plot_err<E: std::fmt::Debug>(e: E) -> anyhow::Error {
    anyhow::anyhow!("plotting failed: {e:?}")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ranges a figure meets: around zero, tiny, huge, negative, offsets.
    fn ranges() -> Vec<(f64, f64)> {
        let mut v = vec![
            (-1.0, 1.0),
            (-0.3, 0.7),
            (-1e-17, 0.9),
            (-0.05, 0.05),
            (-2e-4, 1e-4),
            (-3e6, 1e6),
            (-12.5, 0.1),
            (0.95, 1.05),
            (1.0 - 1e-12, 1.0 + 1e-12),
            (-7.3, -0.2),
        ];
        // A sweep of spans and offsets, so that ticks land on zero from
        // many directions.
        for k in -6..=6 {
            let span = 10f64.powi(k) * 1.7;
            for off in [-0.5, -0.33, -0.1, 0.0] {
                v.push((off * span, (1.0 + off) * span));
            }
        }
        v
    }

    #[test]
    fn no_tick_reads_minus_zero() {
        for (lo, hi) in ranges() {
            for n in [3, 6, 11] {
                let ticks = tick_values(lo, hi, n);
                let f = TickFormat::for_ticks(&ticks);
                for t in ticks {
                    let s = f.format(t);
                    let digits_zero = !s
                        .split('e')
                        .next()
                        .unwrap()
                        .bytes()
                        .any(|b| (b'1'..=b'9').contains(&b));
                    assert!(!(s.starts_with('-') && digits_zero), "{s} on [{lo}, {hi}]");
                }
            }
        }
        // A zero computed as a rounding residue.
        let f = TickFormat::for_ticks(&[-0.5, -1e-17, 0.5]);
        assert_eq!(f.format(-1e-17), "0.0");
        assert_eq!(f.format(-0.0), "0.0");
        let f = TickFormat::for_ticks(&[-2e5, -1e-12, 2e5]);
        assert_eq!(f.format(-1e-12), "0");
    }

    #[test]
    fn distinct_ticks_print_distinct_labels() {
        for (lo, hi) in ranges() {
            let (lo, hi) = padded(lo, hi, 0.05);
            let ticks = tick_values(lo, hi, Y_TICKS);
            let f = TickFormat::for_ticks(&ticks);
            let labels: Vec<String> = ticks.iter().map(|&t| f.format(t)).collect();
            let mut uniq = labels.clone();
            uniq.dedup();
            assert_eq!(uniq.len(), labels.len(), "{labels:?} on [{lo}, {hi}]");
        }
        // The constant state of a client record (every row 1) used to
        // print "1.0" at every tick.
        let y = y_range(
            &[Series::new("c", vec![(0.0, 1.0), (1.0, 1.0)])],
            &YAxis::Full,
        );
        let ticks = tick_values(y.lo, y.hi, Y_TICKS);
        let f = TickFormat::for_ticks(&ticks);
        assert!(ticks.len() > 1);
        let labels: Vec<String> = ticks.iter().map(|&t| f.format(t)).collect();
        assert!(labels.windows(2).all(|w| w[0] != w[1]), "{labels:?}");
    }

    #[test]
    fn state_axis_is_labelled_with_the_state_names() {
        let s = Series::new(
            "state",
            vec![(0.0, 0.0), (1.0, 1.0), (2.0, 1.0), (3.0, 2.0)],
        );
        let y = y_range(&[s], &YAxis::States(SERVER_STATES));
        let ticks = tick_values(y.lo, y.hi, (y.hi - y.lo).round() as usize);
        let labels: Vec<String> = ticks
            .iter()
            .map(|&t| state_label(t, SERVER_STATES))
            .filter(|l| !l.is_empty())
            .collect();
        assert_eq!(labels, ["idle", "engaged", "hold"]);
        // Even a record that only ever says engaged gets the whole axis.
        let only = Series::new("state", vec![(0.0, 1.0), (5.0, 1.0)]);
        let y = y_range(&[only], &YAxis::States(SERVER_STATES));
        assert_eq!((y.lo, y.hi), (-0.5, 2.5));
        assert_eq!(state_label(0.5, SERVER_STATES), "");
        assert_eq!(state_label(1.0 + 1e-12, SERVER_STATES), "engaged");
        assert_eq!(state_label(7.0, SERVER_STATES), "7");
    }

    /// A sliding variable: small noise and two spikes of 1e6 times it.
    fn spiky() -> Series {
        Series::new(
            "S",
            (0..20_000)
                .map(|i| {
                    let t = i as f64 * 1e-3;
                    let y = match i {
                        500..=510 => 5e6,
                        9000 => -3e6,
                        _ => (i as f64 * 0.37).sin(),
                    };
                    (t, y)
                })
                .collect(),
        )
    }

    #[test]
    fn robust_axis_clips_spikes_and_says_so() {
        let s = spiky();
        let y = y_range(std::slice::from_ref(&s), &YAxis::Robust);
        assert!(y.hi < 10.0 && y.lo > -10.0, "{y:?}");
        assert!(y.clipped_above && y.clipped_below);
        assert_eq!(y.beyond, 12);
        // Without spikes the robust axis is the full one.
        let calm = Series::new(
            "S",
            (0..1000).map(|i| (i as f64, (i as f64).sin())).collect(),
        );
        let a = y_range(std::slice::from_ref(&calm), &YAxis::Robust);
        let b = y_range(std::slice::from_ref(&calm), &YAxis::Full);
        assert_eq!(a, b);
    }

    #[test]
    fn clipping_keeps_every_point_inside_and_the_inside_exact() {
        let s = spiky();
        let y = y_range(std::slice::from_ref(&s), &YAxis::Robust);
        let x = (1.0, 15.0);
        let drawn = clip_polyline(&s.points, x, (y.lo, y.hi));
        assert!(drawn
            .iter()
            .all(|p| (x.0..=x.1).contains(&p.0) && (y.lo..=y.hi).contains(&p.1)));
        // Every point inside the box is drawn where it is.
        for p in s
            .points
            .iter()
            .filter(|p| (x.0..=x.1).contains(&p.0) && (y.lo..=y.hi).contains(&p.1))
        {
            assert!(drawn.contains(p), "{p:?} moved");
        }
        // The crossing of a border is on it, at the interpolated place.
        let d = clip_polyline(&[(0.0, 0.0), (2.0, 4.0)], (0.0, 2.0), (0.0, 2.0));
        assert_eq!(d, [(0.0, 0.0), (1.0, 2.0), (2.0, 2.0)]);
    }

    fn panel_on(x_label: &str, pts: Vec<(f64, f64)>) -> Panel {
        Panel {
            title: "p".into(),
            x_label: x_label.into(),
            y_label: "y".into(),
            series: vec![Series::new("s", pts)],
        }
    }

    #[test]
    fn panels_of_one_quantity_share_the_x_range() {
        let a = panel_on("t [s]", vec![(-0.4, 1.0), (3.0, 2.0)]);
        let b = panel_on("t [s]", vec![(0.0, 5.0), (9.5, 1.0)]);
        let c = panel_on("round trip [ms]", vec![(0.0, 1.0), (400.0, 2.0)]);
        let r = shared_x_ranges(&[&a, &b, &c]);
        assert_eq!(r[0], r[1]);
        assert_eq!(r[0], (-0.4, 9.5), "time series fill the range");
        // An end just short of a tick reaches it.
        let d = panel_on("t [s]", vec![(0.0, 1.0), (9.9999, 2.0)]);
        assert_eq!(shared_x_ranges(&[&d])[0], (0.0, 10.0));
        assert_ne!(r[2], r[0]);
        assert!(r[2].0 < 0.0 && r[2].1 > 400.0 || r[2] == (0.0, 400.0));
    }

    #[test]
    fn the_legend_goes_where_there_is_no_data() {
        let plot = (1000.0, 200.0);
        let legend = (200.0, 60.0);
        // A ramp from the lower left to the upper right: both of those
        // corners are taken, the upper left is free.
        let ramp = vec![vec![(0.0, 200.0), (1000.0, 0.0)]];
        let c = legend_corner(&ramp, plot, legend);
        assert_eq!(c, Some(Corner::UpperLeft));
        // Nothing of the curve is in the box.
        let b = legend_box(Corner::UpperLeft, plot, legend);
        assert!(!segment_hits(ramp[0][0], ramp[0][1], b));
        // A curve across the top and one across the bottom: no corner.
        let bands = vec![
            vec![(0.0, 20.0), (1000.0, 20.0)],
            vec![(0.0, 180.0), (1000.0, 180.0)],
        ];
        assert_eq!(legend_corner(&bands, plot, legend), None);
        // Data only in the upper right: the first corner tried is taken.
        let top_right = vec![vec![(900.0, 10.0), (990.0, 30.0)]];
        assert_eq!(
            legend_corner(&top_right, plot, legend),
            Some(Corner::UpperLeft)
        );
        // A legend larger than the plot has no corner.
        assert_eq!(legend_corner(&[], plot, (2000.0, 10.0)), None);
    }

    #[test]
    fn band_rows_wrap_in_order() {
        assert_eq!(
            band_rows(&[300.0, 300.0, 300.0, 300.0], 1000.0),
            vec![vec![0, 1, 2], vec![3]]
        );
        assert_eq!(band_rows(&[1200.0], 1000.0), vec![vec![0]]);
    }

    #[test]
    fn dashes_alternate_along_the_length() {
        let d = dashes(&[(0.0, 0.0), (10.0, 0.0), (30.0, 0.0)], 8.0, 5.0);
        assert_eq!(d[0], [(0.0, 0.0), (8.0, 0.0)]);
        assert_eq!(d[1], [(13.0, 0.0), (21.0, 0.0)]);
        assert_eq!(d[2], [(26.0, 0.0), (30.0, 0.0)]);
        assert_eq!(d.len(), 3);
    }

    #[test]
    fn states_draw_as_stairs() {
        let s = steps(&[(0.0, 0.0), (1.0, 0.0), (2.0, 1.0), (3.0, 1.0)]);
        assert_eq!(s, [(0.0, 0.0), (2.0, 0.0), (2.0, 1.0), (3.0, 1.0)]);
    }

    /// Rendered, a spiky series stays inside its panel's plot area: no
    /// pixel of its colour in the caption, the label areas or the next
    /// panel.
    #[test]
    fn a_spiky_series_is_drawn_inside_its_panel() {
        let (w, h) = (1100u32, 60 + 2 * 320);
        let mut rgb = vec![0u8; (w * h * 3) as usize];
        let top = Panel {
            title: "S".into(),
            x_label: "t [s]".into(),
            y_label: "S".into(),
            series: vec![spiky()],
        };
        let below = Panel {
            title: "other".into(),
            x_label: "t [s]".into(),
            y_label: "y".into(),
            series: vec![Series::reference("r", vec![(0.0, 0.0), (20.0, 1.0)])],
        };
        let boxes = draw_panels(
            &mut rgb,
            (w, h),
            "test",
            &[(&top, &YAxis::Robust), (&below, &YAxis::Full)],
        )
        .unwrap();
        let blue = COLORS[0];
        let mut rows = (u32::MAX, 0);
        let mut cols = (u32::MAX, 0);
        for (i, px) in rgb.chunks_exact(3).enumerate() {
            if (px[0], px[1], px[2]) == (blue.0, blue.1, blue.2) {
                let (x, y) = (i as u32 % w, i as u32 / w);
                rows = (rows.0.min(y), rows.1.max(y));
                cols = (cols.0.min(x), cols.1.max(x));
            }
        }
        assert!(rows.0 <= rows.1, "the series was drawn");
        // Inside the first panel's plot area, give or take the line's
        // width: not over the caption, the labels or the next panel.
        let (bx, by) = boxes[0].clone();
        assert!(bx.end <= boxes[1].0.end && by.end < boxes[1].1.start);
        assert!(
            rows.0 as i32 >= by.start - 1 && rows.1 as i32 <= by.end + 1,
            "{rows:?} {by:?}"
        );
        assert!(
            cols.0 as i32 >= bx.start - 1 && cols.1 as i32 <= bx.end + 1,
            "{cols:?} {bx:?}"
        );
        // The spikes reach the top and bottom edges (drawn on them).
        assert!(
            rows.0 as i32 <= by.start + 1 && rows.1 as i32 >= by.end - 2,
            "{rows:?} {by:?}"
        );
    }

    #[test]
    fn decimation_keeps_the_peak() {
        let mut pts: Vec<(f64, f64)> = (0..100_000).map(|i| (i as f64, 0.0)).collect();
        pts[54_321].1 = 7.0;
        let d = decimate(&pts);
        assert!(d.len() <= MAX_POINTS + 3);
        assert!(d.iter().any(|p| p.1 == 7.0));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0), "order kept");
    }

    #[test]
    fn writes_a_png() {
        let dir = std::env::temp_dir().join(format!("teleop-plot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.png");
        let s = Series::new(
            "sin",
            (0..500)
                .map(|i| (i as f64 * 0.01, (i as f64 * 0.01).sin()))
                .collect(),
        );
        plot_panels(
            &path,
            "test",
            &[Panel {
                title: "a".into(),
                x_label: "t [s]".into(),
                y_label: "y".into(),
                series: vec![s],
            }],
        )
        .unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
        std::fs::remove_dir_all(&dir).ok();
    }
}
