//! `trajectory.png` of a flight, drawn with plotters: ground truth, VO-only dead reckoning, the
//! fused estimate, the map fixes (fused or not), 2σ ellipses of the fused estimate, and the
//! errors against time.
//!
//! Text needs a TrueType font: DejaVu Sans from Debian's `fonts-dejavu-core` (scripts/setup
//! installs it), or the file that `$PILOTAGE_FONT` names.

use crate::eval::fly::FlightLog;
use crate::eval::fly::Step;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("font {path}: {why}")]
    Font { path: PathBuf, why: String },
    #[error("drawing: {0}")]
    Draw(String),
    #[error("{path}: {source}")]
    Write { path: PathBuf, source: image::ImageError },
    #[error("nothing to plot: the flight has no steps")]
    Empty,
}

fn draw_err<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

fn ensure_font() -> Result<(), PlotError> {
    static FONT: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    let path = std::env::var_os("PILOTAGE_FONT").map_or_else(|| PathBuf::from(DEFAULT_FONT), PathBuf::from);
    let r = FONT.get_or_init(|| {
        let bytes = std::fs::read(&path).map_err(|e| e.to_string())?;
        // plotters keeps the font for the life of the program.
        let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
        plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
            .map_err(|_| "not a TrueType/OpenType font".to_string())
    });
    r.clone().map_err(|why| PlotError::Font { path, why })
}

/// Draws the flight into a PNG of `width`×`height` px. `ellipse_every` s between 2σ ellipses.
pub fn trajectory_png(
    log: &FlightLog,
    path: &Path,
    width: u32,
    height: u32,
    ellipse_every: f64,
) -> Result<(), PlotError> {
    ensure_font()?;
    let steps = &log.steps;
    if steps.is_empty() {
        return Err(PlotError::Empty);
    }
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let (left, right) = root.split_horizontally(height.min(width * 5 / 8));
        draw_map(&left, log, ellipse_every)?;
        let (top, bottom) = right.split_vertically(height / 2);
        draw_errors(&top, steps)?;
        draw_vo_errors(&bottom, steps)?;
        root.present().map_err(draw_err)?;
    }
    let img = image::RgbImage::from_raw(width, height, buf).ok_or(PlotError::Empty)?;
    img.save(path).map_err(|source| PlotError::Write { path: path.to_path_buf(), source })
}

fn draw_map<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    log: &FlightLog,
    every: f64,
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let s = &log.steps;
    // Equal metres per pixel on both axes: a square area around everything drawn.
    let pts = s.iter().flat_map(|s| [s.truth_ne, s.estimate_ne, s.vo_only_ne]);
    let (mut n0, mut n1, mut e0, mut e1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (n, e) in pts {
        n0 = n0.min(n);
        n1 = n1.max(n);
        e0 = e0.min(e);
        e1 = e1.max(e);
    }
    let side = (n1 - n0).max(e1 - e0).max(10.0) * 1.08;
    let (cn, ce) = (0.5 * (n0 + n1), 0.5 * (e0 + e1));
    let mut chart = ChartBuilder::on(area)
        .caption(
            format!(
                "Flight, local frame of the start ({:.5}°, {:.5}°)",
                log.origin_lat_deg, log.origin_lon_deg
            ),
            ("sans-serif", 22),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(ce - side / 2.0..ce + side / 2.0, cn - side / 2.0..cn + side / 2.0)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("east, m")
        .y_desc("north, m")
        .label_style(("sans-serif", 14))
        .draw()
        .map_err(draw_err)?;
    let orange = RGBColor(230, 120, 0);
    let blue = RGBColor(20, 80, 220);
    chart
        .draw_series(LineSeries::new(s.iter().map(|s| (s.truth_ne.1, s.truth_ne.0)), BLACK.stroke_width(3)))
        .map_err(draw_err)?
        .label("ground truth")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK.stroke_width(3)));
    chart
        .draw_series(LineSeries::new(
            s.iter().map(|s| (s.vo_only_ne.1, s.vo_only_ne.0)),
            orange.stroke_width(2),
        ))
        .map_err(draw_err)?
        .label("VO only (dead reckoning)")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], orange.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            s.iter().map(|s| (s.estimate_ne.1, s.estimate_ne.0)),
            blue.stroke_width(2),
        ))
        .map_err(draw_err)?
        .label("fused (VO + map fixes, EKF)")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], blue.stroke_width(2)));
    let origin = crate::geo::LocalFrame::new(crate::geo::Geodetic::new(
        log.origin_lat_deg.to_radians(),
        log.origin_lon_deg.to_radians(),
        0.0,
    ));
    let fix_ne = |f: &crate::eval::fly::ScoredFix| {
        f.position.map(|p| {
            let v = origin.latlon_to_ned(p);
            (v.e, v.n)
        })
    };
    let green = RGBColor(0, 150, 60);
    let fused: Vec<_> = log
        .fixes
        .iter()
        .filter(|f| f.outcome.is_some_and(|o| o.changed_state()))
        .filter_map(fix_ne)
        .collect();
    let other: Vec<_> = log
        .fixes
        .iter()
        .filter(|f| !f.outcome.is_some_and(|o| o.changed_state()))
        .filter_map(fix_ne)
        .collect();
    chart
        .draw_series(fused.iter().map(|&p| Circle::new(p, 3, green.filled())))
        .map_err(draw_err)?
        .label(format!("map fixes fused ({})", fused.len()))
        .legend(move |(x, y)| Circle::new((x + 10, y), 3, green.filled()));
    chart
        .draw_series(other.iter().map(|&p| Cross::new(p, 4, RED.stroke_width(1))))
        .map_err(draw_err)?
        .label(format!("map fixes refused or rejected ({})", other.len()))
        .legend(|(x, y)| Cross::new((x + 10, y), 4, RED.stroke_width(1)));
    // 2σ ellipses of the fused position, every `every` seconds.
    let mut next = s[0].t;
    let mut ellipses = Vec::new();
    for st in s {
        if st.t + 1e-9 < next {
            continue;
        }
        next = st.t + every;
        ellipses.push(ellipse_en(st, 2.0));
    }
    let light = RGBColor(20, 80, 220).mix(0.6);
    chart
        .draw_series(ellipses.into_iter().map(|e| PathElement::new(e, light.stroke_width(1))))
        .map_err(draw_err)?
        .label(format!("2σ, every {every:.0} s"))
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], light.stroke_width(1)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font(("sans-serif", 14))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

/// The k-σ ellipse of a step's position covariance, as (east, north) points.
pub fn ellipse_en(s: &crate::nav::Estimate, k: f64) -> Vec<(f64, f64)> {
    let c = nalgebra::Matrix2::new(
        s.position_cov[0][0],
        s.position_cov[0][1],
        s.position_cov[1][0],
        s.position_cov[1][1],
    );
    let eig = nalgebra::SymmetricEigen::new(c);
    let (l, v) = (eig.eigenvalues, eig.eigenvectors);
    (0..=48)
        .map(|i| {
            let a = i as f64 / 48.0 * std::f64::consts::TAU;
            let (u, w) = (k * l[0].max(0.0).sqrt() * a.cos(), k * l[1].max(0.0).sqrt() * a.sin());
            let n = s.estimate_ne.0 + v[(0, 0)] * u + v[(0, 1)] * w;
            let e = s.estimate_ne.1 + v[(1, 0)] * u + v[(1, 1)] * w;
            (e, n)
        })
        .collect()
}

type TimeChart<'a, DB> = ChartContext<
    'a,
    DB,
    plotters::coord::cartesian::Cartesian2d<
        plotters::coord::types::RangedCoordf64,
        plotters::coord::types::RangedCoordf64,
    >,
>;

/// An error-against-time chart with its axes drawn.
fn time_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, plotters::coord::Shift>,
    caption: &str,
    s: &[Step],
    ymax: f64,
) -> Result<TimeChart<'a, DB>, PlotError>
where
    DB::ErrorType: 'static,
{
    let t1 = s.last().map_or(1.0, |s| s.t).max(s[0].t + 1e-3);
    let mut chart = ChartBuilder::on(area)
        .caption(caption, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(50)
        .build_cartesian_2d(s[0].t..t1, 0.0..ymax)
        .map_err(draw_err)?;
    chart
        .configure_mesh()
        .x_desc("time, s")
        .y_desc("m")
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(draw_err)?;
    Ok(chart)
}

fn draw_errors<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    s: &[Step],
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let fused_max = s.iter().map(|s| s.error.max(2.0 * s.position_std)).fold(0.0, f64::max);
    let ymax = fused_max.clamp(5.0, 60.0) * 1.1;
    let mut chart = time_chart(area, "Horizontal error", s, ymax)?;
    let blue = RGBColor(20, 80, 220);
    let grey = RGBColor(150, 150, 150);
    chart
        .draw_series(LineSeries::new(
            s.iter().filter_map(|s| s.fix_only_error.map(|e| (s.t, e.min(ymax)))),
            grey.stroke_width(1),
        ))
        .map_err(draw_err)?
        .label("fixes only (held, no filter)")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], grey.stroke_width(1)));
    chart
        .draw_series(LineSeries::new(
            s.iter().map(|s| (s.t, (2.0 * s.position_std).min(ymax))),
            blue.mix(0.4).stroke_width(1),
        ))
        .map_err(draw_err)?
        .label("fused 2σ")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], blue.mix(0.4).stroke_width(1)));
    chart
        .draw_series(LineSeries::new(s.iter().map(|s| (s.t, s.error.min(ymax))), blue.stroke_width(2)))
        .map_err(draw_err)?
        .label("fused")
        .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], blue.stroke_width(2)));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font(("sans-serif", 13))
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(draw_err)?;
    Ok(())
}

fn draw_vo_errors<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    s: &[Step],
) -> Result<(), PlotError>
where
    DB::ErrorType: 'static,
{
    let ymax = s.iter().map(|s| s.vo_only_error).fold(1.0, f64::max) * 1.1;
    let mut chart = time_chart(area, "VO-only dead reckoning error", s, ymax)?;
    chart
        .draw_series(LineSeries::new(
            s.iter().map(|s| (s.t, s.vo_only_error)),
            RGBColor(230, 120, 0).stroke_width(2),
        ))
        .map_err(draw_err)?;
    // VO failures as marks on the time axis.
    chart
        .draw_series(s.iter().filter(|s| s.vo_failed).map(|s| Circle::new((s.t, 0.0), 2, RED.filled())))
        .map_err(draw_err)?;
    Ok(())
}

#[cfg(feature = "nn")]
/// A reliability diagram (`reliability.png` of `pilotage eval regress`): for each nominal
/// probability p of the bivariate ellipse, the share of test views inside it, one curve per
/// entry of `curves` (name, points (p, observed)), and the diagonal of perfect calibration.
pub fn reliability_png(
    path: &Path,
    title: &str,
    curves: &[(String, Vec<(f64, f64)>)],
    width: u32,
    height: u32,
) -> Result<(), PlotError> {
    ensure_font()?;
    let mut buf = vec![255u8; (width * height * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (width, height)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(14)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..1.0, 0.0..1.0)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("nominal probability of the ellipse")
            .y_desc("share of test views inside")
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(draw_err)?;
        let grey = RGBColor(150, 150, 150);
        chart
            .draw_series(LineSeries::new([(0.0, 0.0), (1.0, 1.0)], grey.stroke_width(1)))
            .map_err(draw_err)?
            .label("perfect calibration")
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], grey.stroke_width(1)));
        let colours =
            [RGBColor(230, 120, 0), RGBColor(20, 80, 220), RGBColor(30, 150, 60), RGBColor(180, 30, 160)];
        for (i, (name, pts)) in curves.iter().enumerate() {
            let c = colours[i % colours.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(draw_err)?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], c.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled()))).map_err(draw_err)?;
        }
        // The 1σ, 2σ, 3σ levels.
        for p in crate::nn::regression::NOMINAL_COVERAGE {
            chart
                .draw_series(LineSeries::new([(p, 0.0), (p, 1.0)], grey.mix(0.5).stroke_width(1)))
                .map_err(draw_err)?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font(("sans-serif", 13))
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    let img = image::RgbImage::from_raw(width, height, buf).ok_or(PlotError::Empty)?;
    img.save(path).map_err(|source| PlotError::Write { path: path.to_path_buf(), source })
}
