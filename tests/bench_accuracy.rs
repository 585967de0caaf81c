//! The accuracy suite (`srtf bench accuracy`) in its reduced form: every
//! case end to end (precompute, object, compression, a GPU frame) against
//! `srtf reference` (the slab tracer, and the mesh tracer for the
//! skin1-shell material on a sphere, and for the same sphere under an empty
//! shell), at 16 x 16 texels, 2000 photons per light and 256
//! samples per pixel (about 3 minutes on two cores), and the command itself
//! writing its report.
//!
//! The bounds are of two kinds, each said where it is stated:
//! - where the model is accurate (the shell dominates and is tabulated:
//!   low albedo, a thick shell), a tolerance of a few per cent with its
//!   reason;
//! - elsewhere, regression bounds: the worst tile-mean error this reduced
//!   suite measures, plus 2 points for the run-to-run spread of the GPU's
//!   f32 arithmetic and the material's noise at 2000 photons. They keep the
//!   model from getting worse; they are not the targets of issue 23, whose
//!   closing note gives the measured figures and their causes.

use srtf::accuracy::{
    GpuFrames, PAIRS, Row, SPHERE_EMPTY_CASE, SPHERE_LIGHTS, compare, material, model_with, references, sphere, suite,
    summary,
};
use srtf::gpu::{Gpu, GpuOptions};
use srtf::transport::Settings;
use std::process::Command;

const TEXELS: usize = 16;
const PHOTONS: u64 = 2000;
const SPP: u32 = 256;

fn settings() -> Settings {
    Settings { texels: [TEXELS; 2], photons: PHOTONS, ..Settings::default() }
}

/// The worst |tile-mean error| allowed per case, and why.
fn bound(case: &str) -> (f64, &'static str) {
    match case {
        // Albedo 0.5: most light leaves within the tabulated shell, and
        // the gather is exact in single scattering; 3 % is 10 reference SE
        // at grazing light.
        "low-albedo" => (0.03, "tolerance: the shell dominates"),
        // 1.6 mm of skin2: the core's share is small.
        "thick-shell" => (0.046, "regression: measured 2.6 %"),
        "skin1-shell" => (0.089, "regression: measured 6.9 % (the core kernel at 0/80)"),
        "no-shell" => {
            (0.58, "regression: measured 56.0 % (the dipole alone at 60/70, read from the SH near the plate's horizon)")
        }
        "dense-layers" => (0.185, "regression: measured 16.5 % (gather bias, issue 23 item 3)"),
        "mesostructure" => (0.072, "regression: measured 5.1 %"),
        // The material's own noise is 7 % here at 2000 photons; without
        // delta-M scaling the gather's band truncation gave 50.5 %.
        "forward-g0.9" => (0.283, "regression: measured 26.3 % (the moment gather under g 0.9, grazing pairs)"),
        "chromatic" => (0.083, "regression: measured 6.2 %"),
        "thin-shell" => (0.282, "regression: measured 26.2 % (the core kernel under 0.1 mm)"),
        "jade" => (0.044, "regression: measured 2.3 %"),
        // Without delta-M scaling: 90.1 %.
        "skin" => (0.204, "regression: measured 18.4 % (g 0.8: the truncation delta-M leaves, grazing pairs)"),
        other => panic!("no bound for case {other}: add one with its reason"),
    }
}

/// The largest |mean error| allowed on the sphere per channel, by case and
/// light angle from the camera. Every bound but the front-lit tolerance is
/// a regression bound (measured + 2 points): back light is the open part of
/// issue 23 item 1, and the empty shell ([`SPHERE_EMPTY_CASE`]) separates
/// its two causes.
fn sphere_bound(case: &str, deg: f64) -> ([f64; 3], &'static str) {
    match (case == SPHERE_EMPTY_CASE, deg) {
        // Front light: the shell is locally flat over a 10 mm radius and the
        // core kernel is the dipole's near field; 5 % is 10 reference SE.
        (false, 30.0) => ([0.05; 3], "tolerance: front light, measured 2.8 %"),
        (false, 90.0) => ([0.176; 3], "regression: measured 15.6 % (side light)"),
        (false, 150.0) => ([0.769; 3], "regression: measured 74.9 % (back light: the flat shell and the core)"),
        // Straight behind, the reference's G and B come from the thin limb
        // (light that scatters a few times along the short chords near the
        // silhouette), which neither the flat shell nor the diffusing core
        // carries: the model has 5 % and 0.3 % of them. A bound of 100 %
        // still catches light the model should not have (read from the SH
        // alone, `L_c` rings to hundreds of times the exact value in green
        // here: `srtf bench exitance`).
        (false, 180.0) => ([0.501, 1.0, 1.0], "regression: R measured 48.1 % (G and B: the limb's low orders)"),
        // The empty shell: the core kernel alone with a Lambertian exit and
        // no single scattering, so too dark everywhere.
        (true, 30.0) => ([0.156; 3], "regression: measured 13.6 % (Lambertian exit, no single scattering)"),
        (true, 90.0) => ([0.23; 3], "regression: measured 21.0 %"),
        (true, 150.0) => ([0.439; 3], "regression: measured 41.9 % (the core kernel's back light)"),
        (true, 180.0) => ([0.492, 1.0, 1.0], "regression: R measured 47.2 % (G and B: the limb's low orders)"),
        other => panic!("no bound for the sphere at {other:?}"),
    }
}

#[test]
fn the_suite_covers_what_the_issue_asks() {
    let cases = suite();
    assert!(cases.len() >= 8, "{} cases", cases.len());
    let names: Vec<&str> = cases.iter().map(|c| c.name).collect();
    for needed in ["no-shell", "low-albedo", "chromatic", "thin-shell", "thick-shell", "skin1-shell", "forward-g0.9"] {
        assert!(names.contains(&needed), "the suite lacks {needed}: {names:?}");
    }
    assert!(PAIRS.iter().any(|p| p.view_deg == 0.0 && p.light_deg == 0.0), "normal incidence");
    assert!(PAIRS.iter().any(|p| p.view_deg == 60.0 && p.light_deg == 70.0), "60/70");
    for c in &cases {
        c.volume.validate().unwrap_or_else(|e| panic!("{}: {e}", c.name));
    }
}

#[test]
fn reduced_suite_on_the_gpu_against_the_reference() {
    let Some(gpu) = Gpu::start_for_test("bench_accuracy", &GpuOptions::default()) else { return };
    let mut frames = GpuFrames(gpu);
    let mut failures = Vec::new();
    let mut all: Vec<Row> = Vec::new();
    for case in suite() {
        let refs = references(&case, &PAIRS, TEXELS, SPP, 7).unwrap();
        let (tables, material_s) = material(&case, &settings()).unwrap();
        let run = model_with(&case, &tables, material_s, &PAIRS, &mut frames).unwrap();
        if case.name == "skin1-shell" {
            let (rows, cost) = sphere(&tables, &mut frames, TEXELS, SPP, 7).unwrap();
            assert_eq!(rows.len(), 2 * SPHERE_LIGHTS.len());
            assert!(cost.pixels > 100, "{cost:?}");
            for (r, deg) in rows.iter().zip(SPHERE_LIGHTS.iter().flat_map(|d| [*d, *d])) {
                assert_eq!(r.pair.light_deg, deg);
                let (limit, why) = sphere_bound(&r.case, deg);
                let errors = [0, 1, 2].map(|c| r.error(c));
                eprintln!("{} lit at {deg} deg: mean errors {errors:?} (bound {limit:?}, {why})", r.case);
                assert!(r.reference.iter().chain(&r.model).all(|&m| m > 0.0), "{r:?}");
                for c in 0..3 {
                    if errors[c].abs() > limit[c] {
                        failures.push(format!(
                            "{} at {deg} deg, channel {c}: mean error {:.1} % > {:.0} % ({why})",
                            r.case,
                            100.0 * errors[c],
                            100.0 * limit[c]
                        ));
                    }
                }
            }
        }
        let rows = compare(&case, &run, &refs);
        assert_eq!(rows.len(), PAIRS.len());
        let (rms, worst) = summary(&rows);
        let (limit, why) = bound(case.name);
        eprintln!(
            "{}: tile-mean error RMS {:.2} %, worst {:.2} % (bound {:.1} %, {why})",
            case.name,
            100.0 * rms,
            100.0 * worst,
            100.0 * limit
        );
        for r in &rows {
            for c in 0..3 {
                // A frame of zeros or NaN must not pass as a small error.
                assert!(
                    r.reference[c] > 0.0 && r.model[c] > 0.0,
                    "{} {}: model {:?}, reference {:?}",
                    r.case,
                    r.pair.label(),
                    r.model,
                    r.reference
                );
                assert!(r.error(c).is_finite());
                // The reference's tile mean is resolved well enough to judge
                // errors of a few per cent.
                assert!(r.error_se(c) < 0.05, "{} {}: reference SE {:.3}", r.case, r.pair.label(), r.error_se(c));
            }
        }
        if worst > limit {
            failures.push(format!(
                "{}: worst tile-mean error {:.2} % > {:.1} % ({why})",
                case.name,
                100.0 * worst,
                100.0 * limit
            ));
        }
        all.extend(rows);
    }
    let (rms, worst) = summary(&all);
    eprintln!("all: tile-mean error RMS {:.2} %, worst {:.2} %", 100.0 * rms, 100.0 * worst);
    assert!(failures.is_empty(), "{failures:#?}");
}

/// The command end to end: two cases and a sweep on one, written as the
/// report, its charts and its rows.
#[test]
fn the_command_writes_its_report() {
    let out = tempfile::tempdir().unwrap();
    let dir = out.path().join("acc");
    let run = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["bench", "accuracy", "--cpu", "--texels", "8", "--photons", "500", "--spp", "64"])
        .args(["--cases", "low-albedo,thick-shell", "--sweep", "low-albedo", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let md = std::fs::read_to_string(dir.join("accuracy.md")).unwrap();
    assert!(md.contains("bench accuracy --cpu"), "the report names its command");
    assert!(md.contains("| low-albedo | 60/70 |") && md.contains("| thick-shell | 0/0 |"), "{md}");
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("rows.json")).unwrap()).unwrap();
    assert_eq!(rows["rows"].as_array().unwrap().len(), 2 * PAIRS.len());
    // The sweep: the default once per knob, photons /4, /2, x2 and
    // directions -2, +2.
    let sweep = rows["sweep"].as_array().unwrap();
    assert_eq!(sweep.len(), 7);
    assert_eq!(sweep.iter().filter(|p| p["default"] == true).count(), 2);
    for p in sweep {
        assert!(p["material_s"].as_f64().unwrap() > 0.0 && p["rms"].as_f64().unwrap() > 0.0, "{p}");
    }
    for svg in ["errors.svg", "sweep.svg"] {
        let s = std::fs::read_to_string(dir.join(svg)).unwrap();
        assert!(s.starts_with("<svg") || s.contains("<svg "), "{svg}");
        assert!(s.contains("low-albedo"), "{svg} names its case");
    }
    // Unknown cases are refused with the list.
    let bad = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .args(["bench", "accuracy", "--cpu", "--cases", "nope", "--out"])
        .arg(out.path().join("bad"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("low-albedo"));
}
