//! Sizes, ratios and errors of a compressed material, and the error/ratio
//! curve over the number of terms and bands.
//!
//! Sizes are the exact bytes uploaded ([`super::Compressed::uploads`]:
//! texels with their padding lanes, plus the f32 scale/offset tables). The
//! uncompressed size of a component is the f32 table it replaces: `f_shell`
//! for the local and for the environment shell (each alone can render the
//! shell term), `f_core` for the core. Errors are PHYSICS.md's relative RMS
//! against the uncompressed table: over every sampled (view, light, texel,
//! channel) for the local shell and over (view, texel, channel) for the core;
//! for the environment shell, its continuous form over the sphere (see
//! [`mod@super::env`]).

use super::env::{self, Projector};
use super::local::{self, Dims};
use super::{CompressError, Format, Options, check_tables, shapes, upload_bytes};
use crate::hemisphere::Hemisphere;
use crate::transport::material::Tables;
use serde::{Deserialize, Serialize};

/// One packed array of a component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ArrayReport {
    /// Upload name (`shell_maps`, ...).
    pub name: String,
    /// The format chosen.
    pub format: Format,
    /// Bytes uploaded (texels and parameters).
    pub bytes: u64,
    /// Relative RMS error its quantisation adds to the component (against
    /// the unquantised component).
    pub quantisation_rel_rms: f64,
}

/// Size and error of one component.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ComponentReport {
    /// Bytes uploaded.
    pub bytes: u64,
    /// Bytes of the f32 table it replaces.
    pub uncompressed_bytes: u64,
    /// `uncompressed_bytes / bytes`.
    pub ratio: f64,
    /// Relative RMS error against the uncompressed table, all channels.
    pub rel_rms: f64,
    /// The same per channel (R, G, B).
    pub rel_rms_rgb: [f64; 3],
    /// The error before quantisation (truncation alone; 0 for the core).
    pub rel_rms_unquantised: f64,
    /// Its arrays.
    pub arrays: Vec<ArrayReport>,
}

/// Bytes and ratio of a set of components.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Totals {
    /// Bytes uploaded.
    pub bytes: u64,
    /// Bytes of the f32 tables replaced (`f_shell` once, `f_core`).
    pub uncompressed_bytes: u64,
    /// `uncompressed_bytes / bytes`.
    pub ratio: f64,
}

impl Totals {
    fn of(parts: &[&ComponentReport], uncompressed_bytes: u64) -> Totals {
        let bytes = parts.iter().map(|p| p.bytes).sum();
        Totals { bytes, uncompressed_bytes, ratio: uncompressed_bytes as f64 / bytes as f64 }
    }
}

/// The measured sizes and errors of a compressed material.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Report {
    /// Local-shell terms kept.
    pub k: usize,
    /// Environment SH bands.
    pub bands: usize,
    /// The options used.
    pub options: Options,
    /// Local shell: eigen-maps and weights.
    pub local: ComponentReport,
    /// Environment shell: SH coefficients.
    pub env: ComponentReport,
    /// `f_core`.
    pub core: ComponentReport,
    /// The environment shell's relative RMS error at the light samples above
    /// the horizon (quantised coefficients; see [`EnvPoint::rel_rms_upper`]).
    /// The sphere measure in `env` also counts the reconstruction's leakage
    /// below the horizon; for scale, the clamped cosine `max(mu, 0)` alone
    /// has a sphere error of 8.8 % at 4 bands.
    pub env_upper_rel_rms: f64,
    /// Everything uploaded against `f_shell + f_core`.
    pub total: Totals,
    /// A local-lighting renderer's uploads (local shell and core).
    pub local_mode: Totals,
    /// An environment-lighting renderer's uploads (environment shell and core).
    pub env_mode: Totals,
}

impl Report {
    pub(crate) fn new(
        k: usize,
        opts: &Options,
        env_upper_rel_rms: f64,
        local: ComponentReport,
        env: ComponentReport,
        core: ComponentReport,
    ) -> Report {
        let raw = local.uncompressed_bytes + core.uncompressed_bytes;
        Report {
            k,
            bands: opts.bands,
            options: opts.clone(),
            env_upper_rel_rms,
            total: Totals::of(&[&local, &env, &core], raw),
            local_mode: Totals::of(&[&local, &core], raw),
            env_mode: Totals::of(&[&env, &core], raw),
            local,
            env,
            core,
        }
    }
}

/// One point of the local-shell curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LocalPoint {
    /// Terms kept.
    pub k: usize,
    /// Bytes uploaded (maps and weights) in the curve's format.
    pub bytes: u64,
    /// `f_shell` bytes (f32) over `bytes`.
    pub ratio: f64,
    /// Relative RMS error against the material's own table (unquantised).
    pub rel_rms: f64,
    /// The same per channel.
    pub rel_rms_rgb: [f64; 3],
    /// Relative RMS error against the reference material's table, if given.
    pub rel_rms_reference: Option<f64>,
    /// Estimated relative RMS error against the noise-free table, from the
    /// reference and its standard errors (see [`Curve::source_vs_truth`]).
    pub rel_rms_truth: Option<f64>,
}

/// One point of the environment-shell curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvPoint {
    /// SH bands kept.
    pub bands: usize,
    /// Bytes uploaded in the curve's format.
    pub bytes: u64,
    /// `f_shell` bytes (f32) over `bytes`.
    pub ratio: f64,
    /// Relative RMS error (over the sphere) against the material's own table.
    pub rel_rms: f64,
    /// The same per channel.
    pub rel_rms_rgb: [f64; 3],
    /// Relative RMS error at the light samples above the horizon (the
    /// hemisphere's quadrature weights), without the leakage below it.
    pub rel_rms_upper: f64,
    /// Relative RMS error against the reference material's table, if given.
    pub rel_rms_reference: Option<f64>,
}

/// The error/ratio curve of a material (before quantisation; sizes in one
/// format).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Curve {
    /// The format sizes are computed in.
    pub format: Format,
    /// `f_shell` bytes (f32).
    pub shell_uncompressed_bytes: u64,
    /// `f_core` bytes (f32).
    pub core_uncompressed_bytes: u64,
    /// Bytes of the core upload in the curve's format.
    pub core_bytes: u64,
    /// Local shell, `k = 1..=k_max`.
    pub local: Vec<LocalPoint>,
    /// Environment shell, `bands = 1..=bands_max`.
    pub env: Vec<EnvPoint>,
    /// Relative RMS of the material's own `f_shell` against the reference's
    /// (the reference's view of the material's noise), if given.
    pub source_vs_reference: Option<f64>,
    /// The same for the interpolants over the sphere (the environment's
    /// measure).
    pub source_vs_reference_sphere: Option<f64>,
    /// Estimated relative RMS error of the material's own `f_shell` against
    /// the noise-free table. With `r` the reference (independent noise of
    /// variance `se_r^2` per entry, its standard errors), `E sum (a - r)^2 =
    /// sum (a - mu)^2 + sum se_r^2` for any `a` independent of the
    /// reference's noise, so `sqrt((sum (a - r)^2 - sum se_r^2) / (sum r^2 -
    /// sum se_r^2))` estimates `a`'s error against the mean `mu`. Used for
    /// [`LocalPoint::rel_rms_truth`] too.
    pub source_vs_truth: Option<f64>,
}

/// The noise-corrected relative error (see [`Curve::source_vs_truth`]) from
/// per-channel `(sum (a - r)^2, sum r^2)` and `sum se_r^2`.
fn truth(num: [f64; 3], den: [f64; 3], var: f64) -> f64 {
    let (n, d): (f64, f64) = (num.iter().sum(), den.iter().sum());
    ((n - var).max(0.0) / (d - var).max(f64::MIN_POSITIVE)).sqrt()
}

/// The error/ratio curve of `tables` for `k = 1..=k_max` local-shell terms
/// (channels and view blocks of `opts`) and `1..=bands_max` SH bands
/// (projection of `opts`), sizes in `format`, errors before quantisation.
/// With `reference` (the same material at more photons: same settings but
/// the photon count and seed) the errors against it are given too.
pub fn curve(
    tables: &Tables,
    opts: &Options,
    k_max: usize,
    bands_max: usize,
    format: Format,
    reference: Option<&Tables>,
) -> Result<Curve, CompressError> {
    let probe = Options { rank: super::Rank::Fixed(k_max.max(1)), bands: bands_max.max(1), ..opts.clone() };
    probe.validate()?;
    check_tables(tables)?;
    if let Some(r) = reference {
        check_tables(r)?;
        let (a, b) = (&tables.settings, &r.settings);
        if (a.texels, a.view_n, a.light_n) != (b.texels, b.view_n, b.light_n) {
            return Err(CompressError::Tables("the reference's texels or directions differ".into()));
        }
    }
    let s = &tables.settings;
    let (group_of, groups) = local::view_groups(s.view_n, opts.view_block);
    let k_max = k_max.clamp(1, local::max_rank(tables, opts.channels, &groups));
    let d = Dims::of(tables, opts.channels);
    let fit = local::fit(tables, opts.channels, &groups, k_max)?;
    let mut refs: Vec<&[f32]> = vec![&tables.f_shell];
    if let Some(r) = reference {
        refs.push(&r.f_shell);
    }
    let steps = local::errors(d, &group_of, k_max, &fit.maps, &fit.weights, &refs, true);
    let ref_var: f64 = reference.map(|r| r.f_shell_se.iter().map(|x| (*x as f64).powi(2)).sum()).unwrap_or(0.0);
    let shell_raw = (tables.f_shell.len() * 4) as u64;
    let core_raw = (tables.f_core.len() * 4) as u64;
    let size = |k: usize, bands: usize| {
        let sh = shapes(s.texels, s.view_n, s.light_n, groups.len(), k, opts.channels, bands);
        (upload_bytes(&sh[0], format) + upload_bytes(&sh[1], format)) as u64
    };
    let local_pts = steps
        .iter()
        .enumerate()
        .map(|(i, st)| {
            let (rel, rgb) = super::rel(st[0].0, st[0].1);
            let bytes = size(i + 1, 1);
            LocalPoint {
                k: i + 1,
                bytes,
                ratio: shell_raw as f64 / bytes as f64,
                rel_rms: rel,
                rel_rms_rgb: rgb,
                rel_rms_reference: st.get(1).map(|r| super::rel(r.0, r.1).0),
                rel_rms_truth: st.get(1).map(|r| truth(r.0, r.1, ref_var)),
            }
        })
        .collect();
    let pr = Projector::new(&Hemisphere::new(s.light_n), bands_max.max(1))?;
    let ef = env::fit(tables, &pr, opts.projection);
    let against = reference.map(|r| env::errors_against(&ef.coeffs, r, &pr));
    let upper = env::upper_errors(tables, &ef.coeffs, pr.bands)?;
    let env_pts = (0..pr.bands)
        .map(|b| {
            let num: [f64; 3] = std::array::from_fn(|c| ef.truncation[b][c] + ef.deviation[b][c]);
            let (rel, rgb) = super::rel(num, ef.norm2);
            let sh = shapes(s.texels, s.view_n, s.light_n, groups.len(), 1, opts.channels, b + 1);
            let bytes = upload_bytes(&sh[2], format) as u64;
            EnvPoint {
                bands: b + 1,
                bytes,
                ratio: shell_raw as f64 / bytes as f64,
                rel_rms: rel,
                rel_rms_rgb: rgb,
                rel_rms_upper: super::rel(upper[b].0, upper[b].1).0,
                rel_rms_reference: against.as_ref().map(|(e, n)| super::rel(e[b], *n).0),
            }
        })
        .collect();
    let core_shape = shapes(s.texels, s.view_n, s.light_n, 1, 1, opts.channels, 1)[3];
    let (source_vs_reference, source_vs_reference_sphere, source_vs_truth) = match reference {
        Some(r) => {
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for (a, b) in tables.f_shell.iter().zip(&r.f_shell) {
                num += (*a as f64 - *b as f64).powi(2);
                den += (*b as f64).powi(2);
            }
            let samples = if den > 0.0 { (num / den).sqrt() } else { 0.0 };
            let t = truth([num, 0.0, 0.0], [den, 0.0, 0.0], ref_var);
            (Some(samples), Some(sphere_distance(tables, r, &pr)), Some(t))
        }
        None => (None, None, None),
    };
    Ok(Curve {
        format,
        shell_uncompressed_bytes: shell_raw,
        core_uncompressed_bytes: core_raw,
        core_bytes: upload_bytes(&core_shape, format) as u64,
        local: local_pts,
        env: env_pts,
        source_vs_reference,
        source_vs_reference_sphere,
        source_vs_truth,
    })
}

/// Relative L2 distance over the sphere between the interpolants of two
/// materials' `f_shell` (`||f~ - g~|| / ||g~||`, summed over view, texel and
/// channel).
fn sphere_distance(a: &Tables, b: &Tables, pr: &Projector) -> f64 {
    let s = &a.settings;
    let (nv, nl, nt) = (s.view_n * s.view_n, s.light_n * s.light_n, a.texels());
    let (mut num, mut den) = (0.0, 0.0);
    let (mut fd, mut fb) = (vec![0.0; nl], vec![0.0; nl]);
    for v in 0..nv {
        for t in 0..nt {
            for c in 0..3 {
                for l in 0..nl {
                    let i = ((l * nv + v) * nt + t) * 3 + c;
                    fb[l] = b.f_shell[i] as f64;
                    fd[l] = a.f_shell[i] as f64 - fb[l];
                }
                num += pr.norm2(&fd);
                den += pr.norm2(&fb);
            }
        }
    }
    if den > 0.0 { (num / den).sqrt() } else { 0.0 }
}
