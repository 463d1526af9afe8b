//! PNG plots: stacked panels of time series (position tracking, force
//! tracking as in the paper's Figs 8-11) and x-y loops (hysteresis).
//! Fonts are embedded (DejaVu), so plotting needs nothing from the system.

use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

/// One curve: a label and its (x, y) points, in drawing order.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

impl Series {
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            label: label.into(),
            points: points
                .into_iter()
                .filter(|(x, y)| x.is_finite() && y.is_finite())
                .collect(),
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

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(90, 90, 90),
];

/// Most points kept per curve: a min/max envelope per bucket keeps peaks (a
/// puncture's force spike) that plain subsampling would drop.
const MAX_POINTS: usize = 6000;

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

fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for s in series {
        for &(x, y) in &s.points {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if x0 > x1 {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = |a: f64, b: f64| {
        let span = (b - a).abs().max(1e-12 * a.abs().max(1e-12));
        (a - 0.05 * span, b + 0.05 * span)
    };
    (pad(x0, x1), pad(y0, y1))
}

/// Draw panels stacked vertically into one PNG (indexed colour, so that a
/// figure of noisy signals stays a few hundred KB).
pub fn plot_panels(path: &Path, title: &str, panels: &[Panel]) -> anyhow::Result<()> {
    const WIDTH: u32 = 1100;
    let height = 60 + 320 * panels.len() as u32;
    let mut rgb = vec![0u8; (WIDTH * height * 3) as usize];
    draw_panels(&mut rgb, (WIDTH, height), title, panels)?;
    write_indexed_png(path, WIDTH, height, &rgb)
}

fn draw_panels(
    rgb: &mut [u8],
    size: (u32, u32),
    title: &str,
    panels: &[Panel],
) -> anyhow::Result<()> {
    fonts();
    let root = BitMapBackend::with_buffer(rgb, size).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let root = root.titled(title, ("sans-serif", 24)).map_err(plot_err)?;
    let areas = root.split_evenly((panels.len().max(1), 1));
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let ((x0, x1), (y0, y1)) = bounds(&panel.series);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(80)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .x_desc(panel.x_label.as_str())
            .y_desc(panel.y_label.as_str())
            .label_style(("sans-serif", 14))
            .draw()
            .map_err(plot_err)?;
        for (i, s) in panel.series.iter().enumerate() {
            let color = COLORS[i % COLORS.len()];
            chart
                .draw_series(LineSeries::new(decimate(&s.points), color.stroke_width(2)))
                .map_err(plot_err)?
                .label(s.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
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
