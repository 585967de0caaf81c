//! `srtf bench exitance`: the core's exitance on a homogeneous sphere
//! under an empty shell, the model's `pi L_c` at several SH band counts
//! against the exact light tracer ([`srtf::accuracy::exitance`]).

use anyhow::{Context, Result};
use glam::DVec3;
use srtf::accuracy::exitance::{bin_psi_deg, exact, model};
use srtf::accuracy::{empty_shell, material, suite};
use srtf::mesh::builtin;
use srtf::object::{ObjectAsset, ObjectSettings};
use srtf::scene::HomogeneousCore;
use srtf::transport::Settings;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf bench exitance`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The sphere's radius, mm.
    #[arg(long, default_value_t = 10.0)]
    pub radius: f64,
    /// The medium: a row of the measured table (PHYSICS.md).
    #[arg(long, default_value = "skin1")]
    pub core: String,
    /// SH bands of `L_c` to compare (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "4,8")]
    pub bands: Vec<usize>,
    /// Photons per channel of the exact tracer.
    #[arg(long, default_value_t = 400_000)]
    pub photons: u64,
    /// Bins, equal in `cos psi`.
    #[arg(long, default_value_t = 36)]
    pub bins: usize,
}

/// Runs the comparison and prints it as a Markdown table.
pub fn run(a: Args) -> Result<()> {
    let core = HomogeneousCore::measured(&a.core, 0.0).with_context(|| format!("core {:?}", a.core))?;
    let bins = a.bins.max(2);
    let t0 = Instant::now();
    let (ex, se) = exact(&core, a.radius, bins, a.photons, 11);
    let exact_s = t0.elapsed().as_secs_f64();
    // The empty shell's tables, on the grid of a one-layer vacuum tile.
    let case = suite().into_iter().find(|c| c.name == "no-shell").context("the suite's no-shell case")?;
    let (tables, _) = material(&case, &Settings { texels: [16; 2], photons: 2000, ..Settings::default() })?;
    let empty = empty_shell(&tables);
    let (mesh, _) = builtin::uv_sphere(a.radius as f32, 48, 96)?;
    let mut models = Vec::new();
    for &nb in &a.bands {
        let mut s = ObjectSettings::default();
        s.core.bands = nb;
        let t = Instant::now();
        let o =
            ObjectAsset::precompute(mesh.clone(), &empty, "empty shell", &core, &s, &|_| {}, &AtomicBool::new(false))?;
        models.push((nb, model(&o, DVec3::Z, bins), t.elapsed().as_secs_f64()));
    }
    println!("# The core's exitance on a {} sphere of radius {} mm under an empty shell\n", a.core, a.radius);
    println!(
        "Exact: light tracer, {} photons per channel ({exact_s:.1} s). Model: `pi L_c(w_l)` averaged over the vertices \
         of each bin, the default core kernel, per SH band count. psi: angle from the lit pole.\n",
        a.photons
    );
    let mut head = "| psi (deg) | exact R | G | B | rel SE R |".to_string();
    let mut rule = "|---|---|---|---|---|".to_string();
    for (nb, _, s) in &models {
        head += &format!(" {nb} bands ({s:.0} s): model / exact R | G | B |");
        rule += "---|---|---|";
    }
    println!("{head}\n{rule}");
    for b in 0..bins {
        let mut row = format!(
            "| {:.1} | {:.3e} | {:.3e} | {:.3e} | {:.1} % |",
            bin_psi_deg(b, bins),
            ex[b][0],
            ex[b][1],
            ex[b][2],
            100.0 * se[b][0] / ex[b][0].max(f64::MIN_POSITIVE)
        );
        for (_, m, _) in &models {
            for c in 0..3 {
                row += &if ex[b][c] > 0.0 { format!(" {:.3} |", m[b][c] / ex[b][c]) } else { " - |".to_string() };
            }
        }
        println!("{row}");
    }
    Ok(())
}
