//! `srtf bench object`: run time against error for the object precompute
//! (core radiance plus transfer) on a mesh.
//!
//! For each setting of the hierarchical error parameter it reports the wall
//! time of the core radiance (sample projection, shared by all settings and
//! timed once, plus the per-vertex sums) and of the transfer matrices, and
//! the relative RMS of `L_c`'s coefficients against the brute-force sum over
//! the same samples on a random subsample of vertices. A last row compares
//! the shipped spacing with one half as large (brute force on the
//! subsample): the sampling error, which the error parameter does not see.

use anyhow::{Context, Result};
use srtf::core::radiance::{self, CoreSettings};
use srtf::core::transfer::{self, TransferSettings};
use srtf::geom::bvh::Bvh;
use srtf::stats::relative_rms;
use srtf::transport::material::Tables;
use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf bench object`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The material asset.
    #[arg(long)]
    pub material: PathBuf,
    /// A mesh file (default: the built-in given by --builtin).
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// A built-in mesh.
    #[arg(long, default_value = "shape")]
    pub builtin: String,
    /// The core (a measured material name or JSON).
    #[arg(long, default_value = "marble")]
    pub core: String,
    /// Settings of the error parameter, comma-separated.
    #[arg(long, value_delimiter = ',', default_value = "0.3,0.1,0.05,0.02,0.01")]
    pub errors: Vec<f64>,
    /// Vertices in the brute-force subsample.
    #[arg(long, default_value_t = 300)]
    pub subsample: usize,
    /// Also measure the sampling error against half the spacing.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub spacing_check: bool,
}

/// Runs the benchmark and prints a Markdown table.
pub fn run(a: Args) -> Result<()> {
    let (tables, _, _) = Tables::load(&a.material).with_context(|| format!("reading {}", a.material.display()))?;
    let core = super::object::parse_core(&a.core)?;
    let mesh = super::object::load_mesh(a.mesh.as_ref(), Some(&a.builtin), 1.0)?;
    let cancel = AtomicBool::new(false);
    let none = |_: f64| {};
    let nv = mesh.positions.len();
    let threads = rayon::current_num_threads();
    let t0 = Instant::now();
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let bvh_s = t0.elapsed().as_secs_f64();
    // The hierarchical sum over every sample: the split kernel's (the walk
    // kernel's dipole sum stops at its split radius, and its walks are
    // measured by tests/model_vs_mesh_reference.rs).
    let settings = CoreSettings { kernel: srtf::core::slab::CoreKernel::Split, ..CoreSettings::default() };
    let t1 = Instant::now();
    let prepared = radiance::prepare(&mesh, &bvh, &tables, &core, &settings, &none, &cancel)?;
    let project_s = t1.elapsed().as_secs_f64();
    let t2 = Instant::now();
    let tr = transfer::compute(&mesh, &bvh, &TransferSettings::default(), &none, &cancel)?;
    let transfer_s = t2.elapsed().as_secs_f64();
    drop(tr);
    // A fixed random subsample of vertices.
    let mut rng = srtf::sampling::Stream::new(7, 0, 0);
    let mut sub: Vec<usize> =
        (0..a.subsample.min(nv)).map(|_| ((rng.next() * nv as f64) as usize).min(nv - 1)).collect();
    sub.sort_unstable();
    sub.dedup();
    let (brute, _) = prepared.evaluate(&mesh, &tables, &sub, 0.0, true, &none, &cancel)?;
    let brute: Vec<f64> = brute.iter().map(|&x| x as f64).collect();
    println!(
        "mesh: {nv} vertices, {} triangles; core {}; {} samples at {:.3} mm; {threads} threads",
        mesh.triangles.len(),
        a.core,
        prepared.samples.positions.len(),
        prepared.spacing_mm
    );
    println!(
        "shared: BVH {bvh_s:.2} s, sample projection {project_s:.2} s ({} shadow rays); transfer matrices {transfer_s:.2} s",
        prepared.samples.rays
    );
    println!();
    println!(
        "| error parameter | kernel evals / vertex | L_c sums (s) | core + transfer total (s) | rel. RMS vs brute force |"
    );
    println!("|---|---|---|---|---|");
    let all: Vec<usize> = (0..nv).collect();
    for &e in &a.errors {
        let t = Instant::now();
        let (coeffs, evals) = prepared.evaluate(&mesh, &tables, &all, e, false, &none, &cancel)?;
        let sums_s = t.elapsed().as_secs_f64();
        let nk3 = prepared.samples.bands.pow(2) * 3;
        let got: Vec<f64> =
            sub.iter().flat_map(|&v| coeffs[v * nk3..(v + 1) * nk3].iter().map(|&x| x as f64)).collect();
        println!(
            "| {e} | {:.0} | {sums_s:.2} | {:.2} | {:.2e} |",
            evals as f64 / nv as f64,
            bvh_s + project_s + sums_s + transfer_s,
            relative_rms(&got, &brute)
        );
    }
    if a.spacing_check {
        let fine = CoreSettings { spacing_mm: Some(0.5 * prepared.spacing_mm), ..settings.clone() };
        let t = Instant::now();
        let p2 = radiance::prepare(&mesh, &bvh, &tables, &core, &fine, &none, &cancel)?;
        let (b2, _) = p2.evaluate(&mesh, &tables, &sub, 0.0, true, &none, &cancel)?;
        let b2: Vec<f64> = b2.iter().map(|&x| x as f64).collect();
        println!();
        println!(
            "sampling: brute force at spacing {:.3} mm vs {:.3} mm ({} samples, {:.1} s): rel. RMS {:.2e}",
            prepared.spacing_mm,
            p2.spacing_mm,
            p2.samples.positions.len(),
            t.elapsed().as_secs_f64(),
            relative_rms(&brute, &b2)
        );
    }
    Ok(())
}
