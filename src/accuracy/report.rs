//! The accuracy suite's report: Markdown tables and SVG charts
//! ([`crate::plot`]) of its rows and of its parameter sweeps.

use super::{Case, ModelRun, Pair, Row};
use crate::plot::{CHANNELS, Chart, Mark, PALETTE, Series, Style};
use serde::Serialize;
use std::fmt::Write;

/// Percent with a sign, one decimal.
fn pct(x: f64) -> String {
    format!("{:+.1}", 100.0 * x)
}

/// The per-row table: tile-mean error per channel with the reference's
/// standard error, and the per-pixel relative RMS (raw, and with the
/// reference's noise removed in quadrature).
pub fn rows_table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| case | view/light, deg | tile mean error R / G / B, % | reference SE, % | per-pixel rel RMS R / G / B, % | \
         noise removed, % | reference noise, % |\n|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let three = |f: &dyn Fn(usize) -> f64, signed: bool| -> String {
            (0..3)
                .map(|c| if signed { pct(f(c)) } else { format!("{:.1}", 100.0 * f(c)) })
                .collect::<Vec<_>>()
                .join(" / ")
        };
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {} | {} |",
            r.case,
            r.pair.label(),
            three(&|c| r.error(c), true),
            three(&|c| r.error_se(c), false),
            three(&|c| r.pixel_rms[c], false),
            three(&|c| r.pixel_rms_corrected(c), false),
            three(&|c| r.reference_noise[c], false),
        );
    }
    s
}

/// The per-case table: what each volume is, its material's reported noise
/// and the time of each stage.
pub fn cases_table(cases: &[Case], runs: &[ModelRun], rows: &[Row]) -> String {
    let mut s = String::from(
        "| case | volume | core | f_shell rel SE, % | material s | object s | compression s | frames s | reference s | \
         worst tile error, % |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (case, run) in cases.iter().zip(runs) {
        let mine: Vec<Row> = rows.iter().filter(|r| r.case == case.name).cloned().collect();
        let refs: f64 = mine.iter().map(|r| r.reference_s).sum();
        let (_, worst) = super::summary(&mine);
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.2} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |",
            case.name,
            case.what,
            case.core_name,
            100.0 * run.material_noise,
            run.material_s,
            run.object_s,
            run.compress_s,
            run.frames_s,
            refs,
            100.0 * worst
        );
    }
    s
}

/// Tile-mean error by case and pair: cases along x, the pairs spread
/// within each case's slot, one series per channel.
pub fn error_chart(rows: &[Row], cases: &[&str], pairs: &[Pair]) -> Chart {
    // Each case's pairs spread across its slot in their order in `rows`.
    let slot = |r: &Row| -> Option<f64> {
        let i = cases.iter().position(|c| *c == r.case)?;
        let mut mine: Vec<Pair> = Vec::new();
        for q in rows.iter().filter(|q| q.case == r.case) {
            if !mine.contains(&q.pair) {
                mine.push(q.pair);
            }
        }
        let p = mine.iter().position(|p| *p == r.pair)?;
        let spread = if mine.len() > 1 { 0.6 * (p as f64 / (mine.len() - 1) as f64 - 0.5) } else { 0.0 };
        Some(i as f64 + spread)
    };
    let series = ["R", "G", "B"]
        .iter()
        .enumerate()
        .map(|(c, name)| Series {
            name: format!("{name}"),
            points: rows.iter().filter_map(|r| Some((slot(r)?, 100.0 * r.error(c)))).collect(),
            color: CHANNELS[c],
            style: Style::Points,
        })
        .collect();
    Chart {
        title: format!(
            "Tile-mean error against the reference, by case; in each slot the pairs {}{}",
            pairs.iter().map(Pair::label).collect::<Vec<_>>().join(", "),
            if cases.contains(&super::SPHERE_CASE) { " (the sphere: light angles from the camera)" } else { "" }
        ),
        x_label: String::new(),
        y_label: "model / reference - 1, %".into(),
        categories: cases.iter().map(|c| c.to_string()).collect(),
        series,
        hlines: vec![0.0],
        size: Some((900, 520)),
        ..Chart::default()
    }
}

/// One run of a parameter sweep.
#[derive(Clone, Debug, Serialize)]
pub struct SweepPoint {
    /// The knob (e.g. `photons`).
    pub knob: String,
    /// Its value, as written.
    pub value: String,
    /// Whether this is the default.
    pub default: bool,
    /// Shell transport time, s.
    pub material_s: f64,
    /// RMS of the tile-mean errors over the pairs and channels.
    pub rms: f64,
    /// Worst absolute tile-mean error.
    pub worst: f64,
}

/// Error against precompute time, one line per knob, the default marked.
pub fn sweep_chart(case: &str, points: &[SweepPoint]) -> Chart {
    let mut knobs: Vec<&str> = Vec::new();
    for p in points {
        if !knobs.contains(&p.knob.as_str()) {
            knobs.push(&p.knob);
        }
    }
    let series = knobs
        .iter()
        .enumerate()
        .map(|(i, k)| Series {
            name: format!("{k} (RMS over pairs and channels)"),
            points: points.iter().filter(|p| p.knob == *k).map(|p| (p.material_s, 100.0 * p.rms)).collect(),
            color: PALETTE[i % PALETTE.len()],
            style: Style::Line,
        })
        .collect();
    let marks = points
        .iter()
        .map(|p| Mark {
            at: (p.material_s, 100.0 * p.rms),
            label: if p.default { format!("{} (default)", p.value) } else { p.value.clone() },
        })
        .collect();
    Chart {
        title: format!("{case}: tile-mean error against shell transport time"),
        x_label: "shell transport, s (2 cores)".into(),
        y_label: "tile-mean error, RMS %".into(),
        x_log: true,
        series,
        marks,
        ..Chart::default()
    }
}

/// The sweep as a table.
pub fn sweep_table(points: &[SweepPoint]) -> String {
    let mut s = String::from("| knob | value | shell transport s | RMS error, % | worst, % |\n|---|---|---|---|---|\n");
    for p in points {
        let _ = writeln!(
            s,
            "| {} | {}{} | {:.1} | {:.2} | {:.2} |",
            p.knob,
            p.value,
            if p.default { " (default)" } else { "" },
            p.material_s,
            100.0 * p.rms,
            100.0 * p.worst
        );
    }
    s
}
