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
    /// SH bands of `L_c` to compare, without a direction table (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "4")]
    pub bands: Vec<usize>,
    /// Direction table sides to compare, over 4-band SH (comma-separated).
    #[arg(long, value_delimiter = ',', default_value = "8")]
    pub directions: Vec<usize>,
    /// Light directions the model is read at (spread over the sphere; the
    /// exact exitance depends on the angle to the light alone), averaged.
    #[arg(long, default_value_t = 4)]
    pub lights: usize,
    /// Photons per channel of the exact tracer.
    #[arg(long, default_value_t = 400_000)]
    pub photons: u64,
    /// Core sample spacing, mm (default: the object default's).
    #[arg(long)]
    pub spacing: Option<f64>,
    /// The walk kernel's near/far split, diffusion lengths.
    #[arg(long, default_value_t = srtf::core::radiance::default_far_radius())]
    pub far_radius: f64,
    /// Core kernel: walk, split or classical.
    #[arg(long, default_value = "walk")]
    pub kernel: String,
    /// Random walks.
    #[arg(long, default_value_t = srtf::core::radiance::default_walks())]
    pub walks: u64,
    /// Read each table at its own nodes instead (every node, averaged;
    /// the SH at the nodes of an 8 x 8 table): the table's values without
    /// its interpolation.
    #[arg(long)]
    pub on_nodes: bool,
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
    let variants: Vec<(usize, usize)> =
        a.bands.iter().map(|&b| (b, 0)).chain(a.directions.iter().map(|&d| (4, d))).collect();
    // Light directions: +z (on no node of an even table) and a Fibonacci
    // spread.
    let nl = a.lights.max(1);
    let lights: Vec<DVec3> = (0..nl)
        .map(|i| {
            if i == 0 {
                return DVec3::Z;
            }
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / nl as f64;
            let phi = i as f64 * 2.399_963_229_728_653;
            let r = (1.0 - z * z).sqrt();
            DVec3::new(r * phi.cos(), r * phi.sin(), z)
        })
        .collect();
    let mut models = Vec::new();
    for &(nb, nd) in &variants {
        let mut s = ObjectSettings::default();
        s.core.bands = nb;
        s.core.directions = nd;
        s.core.spacing_mm = a.spacing;
        s.core.far_radius = a.far_radius;
        s.core.walks = a.walks;
        s.core.kernel =
            serde_json::from_value(serde_json::json!(a.kernel)).context("--kernel: walk, split or classical")?;
        let t = Instant::now();
        let o =
            ObjectAsset::precompute(mesh.clone(), &empty, "empty shell", &core, &s, &|_| {}, &AtomicBool::new(false))?;
        let secs = t.elapsed().as_secs_f64();
        let mut m = vec![[0.0f64; 3]; bins];
        let at: Vec<DVec3> = if a.on_nodes {
            srtf::core::table::OctaTable::new(if nd == 0 { 8 } else { nd }).directions()
        } else {
            lights.clone()
        };
        for l in &at {
            for (acc, v) in m.iter_mut().zip(model(&o, *l, bins)) {
                for c in 0..3 {
                    acc[c] += v[c] / at.len() as f64;
                }
            }
        }
        let name = if nd == 0 { format!("{nb}-band SH") } else { format!("{nd}x{nd} table") };
        models.push((name, m, secs));
    }
    println!("# The core's exitance on a {} sphere of radius {} mm under an empty shell\n", a.core, a.radius);
    println!(
        "Exact: light tracer, {} photons per channel ({exact_s:.1} s). Model: `pi L_c(w_l)` averaged over the vertices \
         of each bin, the default core kernel, read at {nl} light directions and averaged, per SH band count or \
         direction table. psi: angle from the lit pole.\n",
        a.photons
    );
    let mut head = "| psi (deg) | exact R | G | B | rel SE R |".to_string();
    let mut rule = "|---|---|---|---|---|".to_string();
    for (nb, _, s) in &models {
        head += &format!(" {nb} ({s:.0} s): model / exact R | G | B |");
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
