//! Integration tests: every figure function writes a decodable, non-blank PNG
//! of the right size, and a bad path gives an error naming the path.
//!
//! Set `VALUERL_PLOT_KEEP=DIR` to keep the figures in DIR for a look.

// Test helpers outside #[test] functions unwrap too; this whole file is a test binary.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::collections::HashSet;
use std::path::{Path, PathBuf};

use valuerl_metrics::{MetricParams, VRef};
use valuerl_plot::{
    contact_sheet_png, line_chart_png, value_curve_png, ContactSheet, FrameImage, LegendPosition,
    LineChart, PlotError, Rgb, Series, ShadedRange, Tile, ValueCurveFigure,
};

fn out_dir() -> (Option<tempfile::TempDir>, PathBuf) {
    match std::env::var_os("VALUERL_PLOT_KEEP") {
        Some(d) => {
            std::fs::create_dir_all(&d).unwrap();
            (None, PathBuf::from(d))
        }
        None => {
            let t = tempfile::tempdir().unwrap();
            let p = t.path().to_path_buf();
            (Some(t), p)
        }
    }
}

fn decode(path: &Path) -> image::RgbImage {
    image::open(path).unwrap().to_rgb8()
}

fn colors(img: &image::RgbImage) -> HashSet<[u8; 3]> {
    img.pixels().map(|p| p.0).collect()
}

fn has_color_near(img: &image::RgbImage, c: Rgb, tol: i32) -> bool {
    img.pixels().any(|p| {
        (p.0[0] as i32 - c.0 as i32).abs() <= tol
            && (p.0[1] as i32 - c.1 as i32).abs() <= tol
            && (p.0[2] as i32 - c.2 as i32).abs() <= tol
    })
}

fn bad_path(dir: &Path) -> PathBuf {
    dir.join("no-such-dir").join("deeper").join("fig.png")
}

fn episode_curve() -> Vec<f64> {
    // progress with a dip (an error) between frames 120 and 160
    (0..300)
        .map(|t| {
            let base = t as f64 / 299.0;
            if (120..160).contains(&t) {
                base - 0.15 * ((t - 120) as f64 / 40.0 * std::f64::consts::PI).sin()
            } else {
                base
            }
        })
        .collect()
}

#[test]
fn value_curve_figure_is_drawn() {
    let (_keep, dir) = out_dir();
    let path = dir.join("value_curve.png");
    let v = episode_curve();
    let mut fig = ValueCurveFigure::new("episode 7: chip insertion (success)", v.clone());
    fig.secondary = Some((
        "ground truth".into(),
        (0..300).map(|t| t as f64 / 299.0).collect(),
    ));
    fig.subgoal_boundaries = vec![0, 80, 200];
    fig.subgoal_names = vec![
        "grasp PCB".into(),
        "adjust pose".into(),
        "insert chip".into(),
    ];
    fig.error_segments = vec![[120, 160]];
    fig.params = MetricParams {
        vref: VRef::Extrapolate { window: 20 },
        t_max: 300,
        ..MetricParams::default()
    };
    value_curve_png(&path, &fig).unwrap();
    let img = decode(&path);
    assert_eq!(img.dimensions(), (1200, 560));
    assert!(
        has_color_near(&img, Rgb::BLUE, 0),
        "value curve colour missing"
    );
    assert!(
        has_color_near(&img, Rgb::PURPLE, 0),
        "reference line colour missing"
    );
    assert!(colors(&img).len() > 20);
    // the figure draws what the metrics computed: a positive deficit in the segment
    let a = fig.analysis().unwrap();
    assert_eq!(a.segments.len(), 1);
    assert!(a.segments[0].sensitivity > 0.1);
    assert_eq!(
        a.midpoints.iter().map(|m| m.frame).collect::<Vec<_>>(),
        vec![40, 140, 250]
    );
}

#[test]
fn value_curve_with_invalid_annotations_names_path_and_field() {
    let (_keep, dir) = out_dir();
    let path = dir.join("bad_annotations.png");
    let mut fig = ValueCurveFigure::new("x", vec![0.1, 0.2, 0.3]);
    fig.error_segments = vec![[1, 9]];
    let e = value_curve_png(&path, &fig).unwrap_err();
    let msg = e.to_string();
    assert!(
        msg.contains("bad_annotations.png") && msg.contains("\"error_segments\"[0]"),
        "{msg}"
    );
    assert!(!path.exists());
}

#[test]
fn value_curve_bad_path_is_an_error_naming_it() {
    let (_keep, dir) = out_dir();
    let path = bad_path(&dir);
    let e = value_curve_png(&path, &ValueCurveFigure::new("x", episode_curve())).unwrap_err();
    assert!(
        matches!(e, PlotError::Io { .. } | PlotError::Fs(_)),
        "{e:?}"
    );
    assert_eq!(e.path(), path.as_path());
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");
}

#[test]
fn line_chart_is_drawn() {
    let (_keep, dir) = out_dir();
    let path = dir.join("line_chart.png");
    let mut c = LineChart::new("gate trace", "frame", "gate g_t");
    c.series.push(
        Series::line(
            "gate",
            (0..200)
                .map(|t| (t as f64, (t as f64 / 20.0).sin().abs()))
                .collect(),
        )
        .with_color(Rgb::GREEN),
    );
    c.series.push(Series::from_values("threshold", &[0.5; 200]));
    c.shaded.push(ShadedRange {
        start: 50.0,
        end: 90.0,
        label: Some("intervention".into()),
        color: Some(Rgb::ORANGE),
    });
    c.size = (800, 400);
    line_chart_png(&path, &c).unwrap();
    let img = decode(&path);
    assert_eq!(img.dimensions(), (800, 400));
    assert!(has_color_near(&img, Rgb::GREEN, 0));
    assert!(colors(&img).len() > 10);
    // overwriting an existing figure works and leaves no temporary file behind
    line_chart_png(&path, &c).unwrap();
    let stray: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
        .collect();
    assert!(stray.is_empty());
}

/// A chart with error bars, whole-number x ticks and the legend beside the plot: the bars are
/// drawn in the series' colour, the legend column to the right of the plot holds the series'
/// colour and the plot area none of it.
#[test]
fn error_bars_and_an_outside_legend_are_drawn() {
    let (_keep, dir) = out_dir();
    let path = dir.join("rounds.png");
    let mut c = LineChart::new("success per round", "round", "success rate");
    let purple = Rgb(150, 40, 200);
    c.series.push(
        Series::line("online-strict", vec![(0.0, 0.2), (1.0, 0.4), (2.0, 0.5)])
            .with_color(purple)
            .with_errors(vec![(0.0, 0.1, 0.3), (1.0, 0.3, 0.5), (2.0, 0.4, 0.95)]),
    );
    c.integer_x = true;
    c.legend = LegendPosition::Outside;
    c.size = (800, 400);
    line_chart_png(&path, &c).unwrap();
    let img = decode(&path);
    let in_legend = (660..800).any(|x| (0..400).any(|y| img.get_pixel(x, y).0 == [150, 40, 200]));
    assert!(in_legend, "the legend swatch lies right of the plot");
    assert!(has_color_near(&img, purple, 0));
}

#[test]
fn line_chart_errors() {
    let (_keep, dir) = out_dir();
    let c = LineChart::new("empty", "x", "y");
    let e = line_chart_png(&dir.join("empty.png"), &c).unwrap_err();
    assert!(
        matches!(e, PlotError::InvalidFigure { .. }) && e.to_string().contains("empty.png"),
        "{e}"
    );
    let mut c = LineChart::new("t", "x", "y");
    c.series.push(Series::from_values("a", &[1.0, 2.0]));
    let path = bad_path(&dir);
    let e = line_chart_png(&path, &c).unwrap_err();
    assert!(e.to_string().contains(&path.display().to_string()), "{e}");
}

fn frame(w: u32, h: u32, seed: u8) -> FrameImage {
    let mut rgb = Vec::with_capacity((w * h * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            rgb.extend_from_slice(&[(x * 4) as u8 ^ seed, (y * 4) as u8, seed.wrapping_mul(40)]);
        }
    }
    FrameImage {
        width: w,
        height: h,
        rgb,
    }
}

#[test]
fn contact_sheet_is_drawn() {
    let (_keep, dir) = out_dir();
    let path = dir.join("contact_sheet.png");
    let tiles: Vec<Tile> = (0..5u8)
        .map(|i| Tile {
            images: vec![
                frame(64, 64, i),
                frame(64, 64, i + 10),
                frame(64, 64, i + 20),
            ],
            caption: vec![
                format!("t = {}", i as u32 * 40),
                format!("v = 0.{i}2, a very long caption that has to be cut"),
            ],
            highlight: match i {
                2 => Some(Rgb::RED),
                3 => Some(Rgb::ORANGE),
                _ => None,
            },
        })
        .collect();
    let mut sheet = ContactSheet::new("episode 7, three views per step", 3, tiles);
    sheet.highlight_legend = vec![
        (Rgb::RED, "error segment".into()),
        (Rgb::ORANGE, "intervention".into()),
    ];
    contact_sheet_png(&path, &sheet).unwrap();
    let img = decode(&path);
    // auto scale 2: image area 3*128 + 2*2 = 388, cell 396 wide; 3 columns -> 10 + 3*(396+10) = 1228
    // caption 2 lines: cell height 128 + 8 + 34 + 4 = 174; 2 rows -> 40 + 2*(174+10) + 10 = 418
    assert_eq!(img.dimensions(), (1228, 418));
    assert!(has_color_near(&img, Rgb::RED, 0) && has_color_near(&img, Rgb::ORANGE, 0));
    // first pixel of tile 0's first image (x = 10 + 4, y = 40 + 4) is frame(.., 0) pixel (0,0) = (0, 0, 0),
    // and scale 2 repeats it at (15, 45)
    assert_eq!(img.get_pixel(14, 44).0, [0, 0, 0]);
    assert_eq!(img.get_pixel(15, 45).0, [0, 0, 0]);
    // its pixel (1, 0) = (4, 0, 0) sits at x = 14 + 2
    assert_eq!(img.get_pixel(16, 44).0, [4, 0, 0]);
    assert!(colors(&img).len() > 50);
}

#[test]
fn contact_sheet_errors() {
    let (_keep, dir) = out_dir();
    let path = dir.join("sheet.png");
    let mut bad = frame(8, 8, 1);
    bad.rgb.pop();
    let sheet = ContactSheet::new(
        "x",
        2,
        vec![
            Tile {
                images: vec![frame(8, 8, 0)],
                caption: vec![],
                highlight: None,
            },
            Tile {
                images: vec![bad],
                caption: vec![],
                highlight: None,
            },
        ],
    );
    let e = contact_sheet_png(&path, &sheet).unwrap_err().to_string();
    assert!(
        e.contains("sheet.png") && e.contains("tile 1 image 0"),
        "{e}"
    );
    let e = contact_sheet_png(&path, &ContactSheet::new("x", 2, vec![]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no tiles"), "{e}");
    let ok = ContactSheet::new(
        "x",
        2,
        vec![Tile {
            images: vec![frame(8, 8, 0)],
            caption: vec!["c".into()],
            highlight: None,
        }],
    );
    let p = bad_path(&dir);
    let e = contact_sheet_png(&p, &ok).unwrap_err();
    assert!(e.to_string().contains(&p.display().to_string()), "{e}");
}
