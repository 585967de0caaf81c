//! `srtf bench precompute`: run time against error for the shell transport.
//!
//! Runs the precompute of one preset at several photon budgets (and light
//! group sizes), then once more with `reference_factor` times the largest
//! budget and another seed, and reports for each run its wall time, its
//! relative RMS difference from that run, the same corrected for the
//! reference run's own noise, and the relative RMS of the standard errors
//! the estimator reports (which should agree with the measured noise).

use anyhow::Result;
use srtf::stats::relative_rms;
use srtf::transport::material::Tables;
use srtf::transport::{Estimator, Precompute, Settings};
use srtf::volume::presets::{PresetSpec, build};
use std::sync::atomic::AtomicBool;
use std::time::Instant;

/// Arguments of `srtf bench precompute`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The preset, as JSON.
    #[arg(long, default_value = r#"{"name":"jade","seed":1}"#)]
    pub preset: String,
    /// Photons per light direction of each run, comma-separated (the
    /// defaults suit the gather estimator; the photon estimator's table in
    /// BENCHMARKS.md used 250,500,1000,2000).
    #[arg(long, value_delimiter = ',', default_value = "2000,4000,8000,16000")]
    pub budgets: Vec<u64>,
    /// Light group sizes to compare, comma-separated (each at most the
    /// number of light directions, to which a larger one is lowered).
    #[arg(long, value_delimiter = ',', default_value = "81")]
    pub groups: Vec<usize>,
    /// The reference run has this many times the largest budget.
    #[arg(long, default_value_t = 16)]
    pub reference_factor: u64,
    /// Texels per side.
    #[arg(long, default_value_t = 64)]
    pub texels: usize,
    /// View and light directions per side.
    #[arg(long, default_value_t = srtf::transport::DEFAULT_DIRECTIONS)]
    pub directions: usize,
    /// Reuse the reference run saved in this material file if it exists
    /// (it must have the same resolution), else compute it and save it there.
    #[arg(long)]
    pub reference_file: Option<std::path::PathBuf>,
    /// The estimator of the timed runs (default: the shipped one).
    #[arg(long, value_enum, default_value = "gather")]
    pub estimator: EstimatorArg,
    /// The estimator of the reference run (default: the timed runs' one).
    #[arg(long, value_enum)]
    pub reference_estimator: Option<EstimatorArg>,
    /// A material from the unbiased photon estimator at the same resolution
    /// (e.g. a reference run of `--estimator photon`): every run's bias is
    /// measured against it, its noise and the run's own removed in
    /// quadrature.
    #[arg(long)]
    pub unbiased_file: Option<std::path::PathBuf>,
    /// Settings of the gather estimator.
    #[command(flatten)]
    pub gather: super::precompute::GatherArgs,
}

/// An estimator on the command line.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
pub enum EstimatorArg {
    /// Photon tracing with next-event estimation (unbiased).
    Photon,
    /// Deterministic single scattering plus tallied moments.
    Gather,
}

impl From<EstimatorArg> for Estimator {
    fn from(e: EstimatorArg) -> Estimator {
        match e {
            EstimatorArg::Photon => Estimator::Photon,
            EstimatorArg::Gather => Estimator::Gather,
        }
    }
}

fn relative_se(t: &Tables) -> f64 {
    let (mut n, mut d) = (0.0, 0.0);
    for (x, s) in t.f_shell.iter().zip(&t.f_shell_se) {
        n += (*s as f64).powi(2);
        d += (*x as f64).powi(2);
    }
    (n / d).sqrt()
}

fn as_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// Runs the benchmark and prints a Markdown table.
pub fn run(a: Args) -> Result<()> {
    let spec: PresetSpec = serde_json::from_str(&a.preset)?;
    let vol = build(&spec)?;
    let base = Settings {
        texels: [a.texels, a.texels],
        view_n: a.directions,
        light_n: a.directions,
        gather: a.gather.settings()?,
        ..Settings::default()
    };
    let go = |photons: u64, group: usize, seed: u64, est: EstimatorArg| -> Result<(Tables, f64)> {
        let group = group.min(base.light_n * base.light_n);
        let s = Settings { photons, light_group: group, seed, estimator: est.into(), ..base.clone() };
        let pre = Precompute::new(&vol, s)?;
        let start = Instant::now();
        let t = pre.run(&|_| {}, &AtomicBool::new(false))?;
        Ok((t, start.elapsed().as_secs_f64()))
    };
    let max_budget = a.budgets.iter().copied().max().unwrap_or(1000);
    let ref_group = a.groups.iter().copied().max().unwrap_or(16);
    eprintln!("reference run: {} photons per light, group {ref_group}", max_budget * a.reference_factor);
    let (reference, ref_secs) = match &a.reference_file {
        Some(p) if p.exists() => {
            let (t, _, _) = Tables::load(p)?;
            anyhow::ensure!(
                t.settings.texels == base.texels && t.settings.view_n == base.view_n,
                "{} has another resolution",
                p.display()
            );
            (t, f64::NAN)
        }
        _ => {
            let est = a.reference_estimator.unwrap_or(a.estimator);
            let (t, secs) = go(max_budget * a.reference_factor, ref_group, 999, est)?;
            if let Some(p) = &a.reference_file {
                t.save(None, p)?;
            }
            (t, secs)
        }
    };
    let ref_se = relative_se(&reference);
    let (rs, rc, ri) = (as_f64(&reference.f_shell), as_f64(&reference.f_core), as_f64(&reference.f_irra));
    println!(
        "Preset `{}`, {} voxels, {}x{} texels, {}x{} views, {}x{} lights, {} threads; reference {} photons/light \
         ({:.0} s, own relative standard error {:.4}).\n",
        a.preset,
        vol.dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join("x"),
        a.texels,
        a.texels,
        a.directions,
        a.directions,
        a.directions,
        a.directions,
        rayon::current_num_threads(),
        max_budget * a.reference_factor,
        ref_secs,
        ref_se
    );
    let unbiased = match &a.unbiased_file {
        Some(p) => {
            let (t, _, _) = Tables::load(p)?;
            anyhow::ensure!(
                t.settings.texels == base.texels && t.settings.view_n == base.view_n,
                "{} has another resolution",
                p.display()
            );
            anyhow::ensure!(
                t.settings.estimator == Estimator::Photon,
                "{} is not from the photon estimator",
                p.display()
            );
            eprintln!("unbiased reference {}: own relative standard error {:.4}", p.display(), relative_se(&t));
            Some(t)
        }
        None => None,
    };
    println!(
        "| estimator | group | photons/light | wall s | f_shell rel RMS vs ref | corrected for ref noise | reported rel SE | f_core rel RMS | f_irra rel RMS | f_shell bias vs unbiased | f_core bias vs unbiased |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    // Bias of `x` (own relative noise `se`) against the unbiased run `u`
    // (own relative noise `su`): the RMS difference with both noises
    // removed in quadrature.
    let bias = |x: &[f32], se: f64, u: &[f32], su: f64| -> f64 {
        let e = relative_rms(&as_f64(x), &as_f64(u));
        (e * e - se * se - su * su).max(0.0).sqrt()
    };
    let rel = |x: &[f32], s: &[f32]| -> f64 {
        let (mut n, mut d) = (0.0, 0.0);
        for (x, s) in x.iter().zip(s) {
            n += (*s as f64).powi(2);
            d += (*x as f64).powi(2);
        }
        (n / d).sqrt()
    };
    for &g in &a.groups {
        for &b in &a.budgets {
            let (t, secs) = go(b, g, 1, a.estimator)?;
            let e = relative_rms(&as_f64(&t.f_shell), &rs);
            let corrected = (e * e - ref_se * ref_se).max(0.0).sqrt();
            let (bs, bc) = match &unbiased {
                Some(u) => (
                    format!(
                        "{:.4}",
                        bias(&t.f_shell, rel(&t.f_shell, &t.f_shell_se), &u.f_shell, rel(&u.f_shell, &u.f_shell_se))
                    ),
                    format!(
                        "{:.4}",
                        bias(&t.f_core, rel(&t.f_core, &t.f_core_se), &u.f_core, rel(&u.f_core, &u.f_core_se))
                    ),
                ),
                None => ("-".into(), "-".into()),
            };
            println!(
                "| {:?} | {g} | {b} | {secs:.1} | {e:.4} | {corrected:.4} | {:.4} | {:.4} | {:.4} | {bs} | {bc} |",
                a.estimator,
                relative_se(&t),
                relative_rms(&as_f64(&t.f_core), &rc),
                relative_rms(&as_f64(&t.f_irra), &ri)
            );
        }
    }
    Ok(())
}
