//! Compression of a material's tables for the GPU (paper, Sec. 4), the
//! compressed-material asset, and the CPU evaluation of the compressed
//! formulas that the GPU renderer's tests compare against.
//!
//! # What is stored
//! - **Local shell** ([`local`]): per view group, `k` eigen-maps over the
//!   texels and, per (view, light), `k` weights, from a truncated SVD of
//!   `f_shell`: `f_shell(t, v, l) ~= sum_j W_j(v, l) E_j^g(v)(t)`. A group is
//!   one view (the paper), a `b x b` block of neighbouring views, or all views
//!   ([`Options::view_block`]); a shared basis makes interpolation between
//!   views cost weights rather than extra map fetches. [`Channels`] says where
//!   colour goes; the default, [`Channels::Stacked`], factors the matrix with
//!   one row per (view, light, channel) and one column per texel: scalar maps
//!   (four per RGBA fetch) with RGB weights.
//! - **Environment shell** ([`mod@env`]): per view, texel and channel, the SH
//!   projection of `f_shell` over the light hemisphere, [`Options::bands`]
//!   bands (default 4), in the local frame (z along the normal).
//! - **Core**: `f_core` as a 3D texture `(texel x, texel y, view)`: x
//!   fastest, then y, then the view sample index (the hemisphere's `j * n +
//!   i`) as depth, RGBA with the alpha lane zero.
//! - `f_back` (f32, `[texel][c]`), kept for object precomputes; the GPU does
//!   not need it (it enters through the per-vertex core radiance), so it is
//!   not an upload.
//!
//! Every GPU array is quantised and packed as [`quant`] describes (one
//! layout: RGBA texture arrays with per-map scale and offset), in the format
//! [`Quant`] picks by measured error, and recorded in the asset.
//!
//! # Uploads (what the renderer binds)
//! [`Compressed::uploads`] lists them with their exact bytes: for each of
//! `shell_maps`, `shell_weights`, `shell_sh`, `core`, a texture array and its
//! f32 `(scale, offset)` table. Shapes (`units x scalars` maps over `width x
//! height`; map `s` of `unit` in layer `unit * ceil(scalars/4) + s/4`, lane
//! `s % 4`):
//!
//! | upload | units | scalars | domain |
//! |---|---|---|---|
//! | `shell_maps` | view groups | `k * mc`, scalar `j * mc + c` | texels |
//! | `shell_weights` | views | `k * wc`, scalar `j * wc + c` | light grid `light_n x light_n` |
//! | `shell_sh` | views | `bands^2 * 3`, scalar `i * 3 + c` | texels |
//! | `core` | views | 3 (RGB) | texels |
//!
//! `mc, wc` = (1, 3) stacked, (3, 1) joint, (3, 3) per channel; `c` in a
//! scalar index is the colour channel where that side has three, else 0.
//!
//! # Evaluation (the formulas the GPU must reproduce)
//! - Local: `f_shell(t, w_v, w_l) = sum_v' b_v' sum_l' a_l' sum_j W[v'][j][l']
//!   E[g(v')][j][t]`, `(v', b_v')` the view lookup of `w_v` with
//!   [`Edge::Linear`](crate::hemisphere::Edge), `(l', a_l')` the light lookup
//!   of `w_l` with `Edge::Zero`; zero for `w_l.z <= 0`.
//!   ([`Compressed::eval_local`].)
//! - Environment: `sum_v' b_v' sum_i c_i(t, v') L_i`, `L` the SH light
//!   vector in the local frame ([`Compressed::eval_env`]).
//! - Core: `sum_v' b_v' f_core(t, v')` ([`Compressed::eval_core`]).
//!
//! # Choices, as measured
//! (`curve_of_a_material_file` in `tests/compress.rs`; "vs truth" is the
//! noise-corrected estimate of [`Curve::source_vs_truth`].)
//! - Channels: at equal map bytes `Stacked` keeps three times the terms of
//!   `Joint`/`PerChannel`. Jade, 8x8 directions, 16x16 texels, 3.1 %
//!   standard error: `Stacked` k = 8 gives 3.2 % (4.2 % vs truth) in 475 kB
//!   (f16); `Joint` needs 868 kB for 3.0 % (4.1 %). Maps pack four per RGBA
//!   layer, so k should be a multiple of 4.
//! - View groups: per view is the most accurate (3.2 % at k = 8); 2x2 blocks
//!   5.9 %, one basis for all views 10 % at the same k, for 4x and 64x
//!   fewer map bytes. A shared basis makes view interpolation cost weights,
//!   not fetches; its error is the price.
//! - Quantisation: unorm8 maps and weights add 0.07-0.2 % on converged
//!   tables and are what [`Quant::Smallest`] picks at the default
//!   tolerance; noisy tables (spiky maps widen each map's range) get
//!   unorm16. The default, [`Quant::Auto`], stores the maps, weights and
//!   core as plain f16 instead (more exact, twice their bytes, no per-view
//!   parameters for the renderer to load) and the shell SH as `Smallest`
//!   does.
//! - Environment: 4 bands leave 17 % over the sphere (11.6 % at the light
//!   samples above the horizon) on jade, against 8.8 % for the clamped
//!   cosine alone: the band count, not the storage, limits this component.
//!   [`Projection::Interpolant`] is the default so that the environment
//!   mode integrates exactly what the local mode's bilinear lookups
//!   interpolate (the renderer's default lookups are piecewise linear:
//!   [`mod@env`] says what that changes);
//!   [`Projection::Midpoint`] is closer to a smooth true function (1.1 %
//!   against 3.6 % at 8x8, test
//!   `interpolant_and_midpoint_projections_measured_against_the_true_function`)
//!   and measured 10.1 % instead of 11.6 % above the horizon on jade.
//!
//! # The asset
//! Kind `CMAT`, version [`file::VERSION`], in the [`crate::asset`] container;
//! see [`mod@file`].

pub mod env;
pub mod eval;
pub mod file;
pub mod local;
pub mod quant;
pub mod report;
mod svd;

pub use quant::{Format, Packed, Shape};
pub use report::{ArrayReport, ComponentReport, Curve, EnvPoint, LocalPoint, Report, Totals, curve};

use crate::asset::AssetError;
use crate::hemisphere::Hemisphere;
use crate::sh::{self, ShError};
use crate::transport::material::Tables;
use serde::{Deserialize, Serialize};

/// Errors of compression, evaluation and the compressed-material asset.
#[derive(Debug, thiserror::Error)]
pub enum CompressError {
    /// An option is out of range.
    #[error("compress: invalid option: {0}")]
    Option(String),
    /// The material's tables do not match their settings.
    #[error("compress: the material's tables are inconsistent: {0}")]
    Tables(String),
    /// A value is not finite.
    #[error("compress: {0} holds a value that is not finite")]
    NotFinite(String),
    /// The SVD's eigendecomposition failed.
    #[error("compress: the factorisation failed: {0}")]
    Factorisation(String),
    /// Spherical-harmonic evaluation failed (band count).
    #[error(transparent)]
    Sh(#[from] ShError),
    /// Reading or writing the asset failed, or the file is not valid.
    #[error(transparent)]
    Asset(#[from] AssetError),
}

/// Where the colour channel goes in the local-shell factorisation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Channels {
    /// Rows (view, light, channel), columns texels: scalar maps, RGB weights.
    /// For the same map bytes it keeps three times the terms of
    /// [`Channels::Joint`] (and fetches four maps per RGBA read).
    Stacked,
    /// Rows (view, light), columns (texel, channel): RGB maps, one weight.
    Joint,
    /// One factorisation per channel: RGB maps, RGB weights (channel `c` of
    /// map `j` pairs with channel `c` of its weight).
    PerChannel,
}

/// How many terms the local shell keeps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Rank {
    /// Exactly `k` terms (at most the matrices' rank).
    Fixed(usize),
    /// The smallest `k <= max` whose truncation error (relative RMS against
    /// the table, before quantisation) is at most `rel_rms`; `max` if none.
    Target {
        /// Relative RMS error target (e.g. 0.02).
        rel_rms: f64,
        /// Largest `k` considered.
        max: usize,
    },
}

/// Which SH projection of the light samples is stored (see [`mod@env`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Projection {
    /// Exact projection of the bilinear interpolant the local mode sees.
    Interpolant,
    /// The hemisphere's quadrature weights (midpoint rule).
    Midpoint,
}

/// How each GPU array's format is chosen.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Quant {
    /// As [`Quant::Smallest`], except for the three arrays the local mode
    /// reads at every pixel under per-view scales and offsets (eigen-maps,
    /// weights, core): those are f16 stored as they are (scale 1, offset 0,
    /// see [`quant`]) whenever that is within `tolerance`, so that the
    /// renderer loads no parameters for them (the weights only up to 8
    /// terms, as many as the renderer's uniform buffers hold in f16). On
    /// lavapipe that makes a local frame 6-9 % cheaper in CPU, for twice
    /// those arrays' bytes (a few MB; the environment shell's SH, most of
    /// the bytes, keeps the smallest format). BENCHMARKS.md, "Frame time",
    /// has the figures.
    Auto {
        /// Added relative RMS error allowed per array (e.g. 0.005).
        tolerance: f64,
    },
    /// Per array, the smallest format (unorm8, then the better of unorm16
    /// and f16, then f32) whose quantisation adds at most `tolerance` of
    /// relative RMS error to its component (against the unquantised
    /// component; eigen-maps are judged with f32 weights, weights with the
    /// chosen maps): the fewest bytes.
    Smallest {
        /// Added relative RMS error allowed per array (e.g. 0.005).
        tolerance: f64,
    },
    /// One format for every array.
    Fixed(Format),
}

/// Options of [`compress`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Options {
    /// Terms of the local shell.
    pub rank: Rank,
    /// Colour handling of the local shell.
    pub channels: Channels,
    /// Side of the view blocks that share one basis: 1 is one basis per view
    /// (the paper), `view_n` or more one basis for all views.
    pub view_block: usize,
    /// SH bands of the environment shell (1 to [`sh::MAX_BANDS`]).
    pub bands: usize,
    /// SH projection of the environment shell.
    pub projection: Projection,
    /// Format selection.
    pub quant: Quant,
}

impl Default for Options {
    fn default() -> Options {
        Options {
            rank: Rank::Fixed(8),
            channels: Channels::Stacked,
            view_block: 1,
            bands: 4,
            projection: Projection::Interpolant,
            quant: Quant::Auto { tolerance: 0.005 },
        }
    }
}

impl Options {
    /// Checks the ranges.
    pub fn validate(&self) -> Result<(), CompressError> {
        let k = match self.rank {
            Rank::Fixed(k) => k,
            Rank::Target { rel_rms, max } => {
                if !(rel_rms.is_finite() && rel_rms >= 0.0) {
                    return Err(CompressError::Option(format!("error target {rel_rms} must be finite and >= 0")));
                }
                max
            }
        };
        if k == 0 {
            return Err(CompressError::Option("the local shell needs at least one term".into()));
        }
        if self.view_block == 0 {
            return Err(CompressError::Option("view_block must be at least 1".into()));
        }
        if self.bands == 0 || self.bands > sh::MAX_BANDS {
            return Err(CompressError::Option(format!("bands {} must be 1 to {}", self.bands, sh::MAX_BANDS)));
        }
        if let Quant::Auto { tolerance } | Quant::Smallest { tolerance } = self.quant
            && !(tolerance.is_finite() && tolerance >= 0.0)
        {
            return Err(CompressError::Option(format!("quantisation tolerance {tolerance} must be finite and >= 0")));
        }
        Ok(())
    }
}

/// A compressed material: everything the GPU renderer uploads, with its
/// measured sizes and errors.
#[derive(Clone, Debug)]
pub struct Compressed {
    /// Texels along x and y.
    pub texels: [usize; 2],
    /// View directions: an `n x n` [`Hemisphere`] grid.
    pub view_n: usize,
    /// Light directions: an `n x n` [`Hemisphere`] grid.
    pub light_n: usize,
    /// Tile size in x and y, mm (one base volume).
    pub tile_mm: [f64; 2],
    /// Content id of the material file it was compressed from, if known.
    pub source_id: Option<String>,
    /// Colour handling of the local shell.
    pub channels: Channels,
    /// Side of the view blocks sharing one basis (1: per view).
    pub view_block: usize,
    /// Terms of the local shell.
    pub k: usize,
    /// SH bands of the environment shell.
    pub bands: usize,
    /// Projection the environment coefficients come from.
    pub projection: Projection,
    /// Eigen-maps (`shell_maps`).
    pub maps: Packed,
    /// Weights (`shell_weights`).
    pub weights: Packed,
    /// Environment SH coefficients (`shell_sh`).
    pub sh: Packed,
    /// `f_core` (`core`).
    pub core: Packed,
    /// `f_back[texel][c]`, f32 (not uploaded).
    pub f_back: Vec<f32>,
    /// Sizes and errors, measured when compressing.
    pub report: Report,
    views: Hemisphere,
    lights: Hemisphere,
    group_of: Vec<usize>,
}

/// What one upload is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Component {
    /// The local-lighting shell (maps and weights).
    LocalShell,
    /// The environment-lighting shell (SH coefficients).
    EnvShell,
    /// `f_core`.
    Core,
}

/// The kind of an upload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UploadKind {
    /// An RGBA texture array (`layers` of `width x height`; `core` is the
    /// same bytes as a 3D texture of depth `layers`).
    Texels {
        /// Lane format.
        format: Format,
        /// Texels per row.
        width: usize,
        /// Rows.
        height: usize,
        /// Layers.
        layers: usize,
    },
    /// f32 `(scale, offset)` pairs, one per map of the texture before it.
    Params {
        /// Maps covered.
        maps: usize,
    },
}

/// One buffer the renderer uploads, with its exact bytes.
#[derive(Clone, Debug)]
pub struct Upload<'a> {
    /// Name (`shell_maps`, `shell_maps.params`, ...).
    pub name: String,
    /// The component it belongs to.
    pub component: Component,
    /// What it is.
    pub kind: UploadKind,
    /// The bytes, little-endian, as uploaded.
    pub data: std::borrow::Cow<'a, [u8]>,
}

/// The shapes of the four packed arrays.
pub(crate) fn shapes(
    texels: [usize; 2],
    view_n: usize,
    light_n: usize,
    groups: usize,
    k: usize,
    channels: Channels,
    bands: usize,
) -> [Shape; 4] {
    let (mc, wc) = local::channel_counts(channels);
    let nv = view_n * view_n;
    let [tx, ty] = texels;
    [
        Shape { units: groups, scalars: k * mc, width: tx, height: ty },
        Shape { units: nv, scalars: k * wc, width: light_n, height: light_n },
        Shape { units: nv, scalars: sh::count(bands) * 3, width: tx, height: ty },
        Shape { units: nv, scalars: 3, width: tx, height: ty },
    ]
}

/// Bytes uploaded for an array of `shape` in `format` (texels and params).
pub fn upload_bytes(shape: &Shape, format: Format) -> usize {
    shape.lanes() * format.bytes() + 8 * shape.maps()
}

/// Checks that the tables match their settings and are finite.
pub(crate) fn check_tables(t: &Tables) -> Result<(), CompressError> {
    let s = &t.settings;
    let nt = s.texels[0] * s.texels[1];
    let (nv, nl) = (s.view_n * s.view_n, s.light_n * s.light_n);
    if nt == 0 || nv == 0 || nl == 0 {
        return Err(CompressError::Tables("no texels, views or lights".into()));
    }
    for (name, a, n) in
        [("f_shell", &t.f_shell, nl * nv * nt * 3), ("f_core", &t.f_core, nv * nt * 3), ("f_back", &t.f_back, nt * 3)]
    {
        if a.len() != n {
            return Err(CompressError::Tables(format!("{name} holds {} values; the settings need {n}", a.len())));
        }
        if a.iter().any(|x| !x.is_finite()) {
            return Err(CompressError::NotFinite(name.into()));
        }
    }
    Ok(())
}

/// Sum over channels of per-channel `(num, den)` to a relative RMS.
fn rel(num: [f64; 3], den: [f64; 3]) -> (f64, [f64; 3]) {
    let r = |n: f64, d: f64| {
        if d > 0.0 {
            (n.max(0.0) / d).sqrt()
        } else if n > 0.0 {
            f64::INFINITY
        } else {
            0.0
        }
    };
    (r(num.iter().sum(), den.iter().sum()), std::array::from_fn(|c| r(num[c], den[c])))
}

/// Words the renderer's uniform buffers of weights hold per (view, light)
/// entry and colour slot (`weight_uniforms` in `render::gpu`): four terms'
/// codes per layer, `words` per RGBA layer of the format, so plain f16 fits
/// up to 8 terms and unorm8 up to 16.
const WEIGHT_ENTRY_WORDS: usize = 4;

/// Picks a format for one array by `quant`; `added` measures the relative
/// RMS error a candidate adds to its component; `per_pixel` says the local
/// mode reads the array at every pixel (see [`Quant::Auto`]). Returns the
/// array and its added error.
fn choose(
    quant: Quant,
    shape: Shape,
    logical: &[f32],
    per_pixel: bool,
    added: &dyn Fn(&Packed) -> f64,
) -> (Packed, f64) {
    match quant {
        Quant::Fixed(f) => {
            let p = Packed::quantise(f, shape, logical);
            let e = added(&p);
            (p, e)
        }
        Quant::Auto { tolerance } if per_pixel => {
            let p = Packed::quantise(Format::F16, shape, logical);
            let e = added(&p);
            if p.is_plain() && e <= tolerance {
                return (p, e);
            }
            choose(Quant::Smallest { tolerance }, shape, logical, false, added)
        }
        Quant::Auto { tolerance } | Quant::Smallest { tolerance } => {
            for class in [&[Format::Unorm8][..], &[Format::Unorm16, Format::F16][..]] {
                let best = class
                    .iter()
                    .map(|&f| {
                        let p = Packed::quantise(f, shape, logical);
                        let e = added(&p);
                        (p, e)
                    })
                    .min_by(|a, b| a.1.total_cmp(&b.1));
                if let Some((p, e)) = best
                    && e <= tolerance
                {
                    return (p, e);
                }
            }
            let p = Packed::quantise(Format::F32, shape, logical);
            let e = added(&p);
            (p, e)
        }
    }
}

/// Compresses a material's tables. `source_id` is the content id of the
/// material file, recorded in the asset.
pub fn compress(tables: &Tables, source_id: Option<&str>, opts: &Options) -> Result<Compressed, CompressError> {
    opts.validate()?;
    check_tables(tables)?;
    let s = &tables.settings;
    let (view_n, light_n, texels) = (s.view_n, s.light_n, s.texels);
    let nt = tables.texels();
    let nv = view_n * view_n;
    let (group_of, groups) = local::view_groups(view_n, opts.view_block);
    let rank_cap = local::max_rank(tables, opts.channels, &groups);
    let d = local::Dims::of(tables, opts.channels);

    // Local shell.
    let k_fit = match opts.rank {
        Rank::Fixed(k) | Rank::Target { max: k, .. } => k.min(rank_cap).max(1),
    };
    let full = local::fit(tables, opts.channels, &groups, k_fit)?;
    let k = match opts.rank {
        Rank::Fixed(_) => k_fit,
        Rank::Target { rel_rms, .. } => {
            (1..=k_fit).find(|&k| local::truncation_error(&full, k) <= rel_rms).unwrap_or(k_fit)
        }
    };
    let (maps, weights) = local::truncate(&full, d, groups.len(), k);
    let [map_shape, weight_shape, sh_shape, core_shape] =
        shapes(texels, view_n, light_n, groups.len(), k, opts.channels, opts.bands);
    let shell_norm: f64 = full.norm2;
    let recon_norm = |m: &[f32], w: &[f32]| -> f64 {
        if shell_norm <= 0.0 {
            return 0.0;
        }
        local::recon_norm2(d, &group_of, k, m, w).iter().sum::<f64>().sqrt() / shell_norm.sqrt()
    };
    let (maps_q, maps_added) = choose(opts.quant, map_shape, &maps, true, &|p: &Packed| {
        let diff: Vec<f32> = p.values.iter().zip(&maps).map(|(a, b)| a - b).collect();
        recon_norm(&diff, &weights)
    });
    // Plain f16 weights only where the renderer keeps them in its uniform
    // buffers as it does the smallest format's ([`WEIGHT_ENTRY_WORDS`]);
    // else their loads would move to the codes texture, which costs more on
    // lavapipe than the parameters they save (BENCHMARKS.md, session 8).
    let (_, wc) = local::channel_counts(opts.channels);
    let plain_weights_fit = weight_shape.layers_per_unit().div_ceil(wc) * Format::F16.bytes() <= WEIGHT_ENTRY_WORDS;
    let (weights_q, weights_added) = choose(opts.quant, weight_shape, &weights, plain_weights_fit, &|p: &Packed| {
        let diff: Vec<f32> = p.values.iter().zip(&weights).map(|(a, b)| a - b).collect();
        recon_norm(&maps_q.values, &diff)
    });
    let refs: [&[f32]; 1] = [&tables.f_shell];
    let e_q = local::errors(d, &group_of, k, &maps_q.values, &weights_q.values, &refs, false);
    let e_u = local::errors(d, &group_of, k, &maps, &weights, &refs, false);
    let (local_rel, local_rgb) = rel(e_q[0][0].0, e_q[0][0].1);
    let (local_unq, _) = rel(e_u[0][0].0, e_u[0][0].1);

    // Environment shell.
    let lights = Hemisphere::new(light_n);
    let pr = env::Projector::new(&lights, opts.bands)?;
    let ef = env::fit(tables, &pr, opts.projection);
    let exact = ef.exact.as_deref().unwrap_or(&ef.coeffs);
    let env_norm: f64 = ef.norm2.iter().sum();
    let (sh_q, sh_added) = choose(opts.quant, sh_shape, &ef.coeffs, false, &|p: &Packed| {
        let dv = env::deviation(&p.values, &ef.coeffs, nt);
        if env_norm > 0.0 { (dv.iter().sum::<f64>() / env_norm).sqrt() } else { 0.0 }
    });
    let b = opts.bands - 1;
    let dev_q = env::deviation(&sh_q.values, exact, nt);
    let (env_rel, env_rgb) = rel(std::array::from_fn(|c| ef.truncation[b][c] + dev_q[c]), ef.norm2);
    let upper = env::upper_errors(tables, &sh_q.values, opts.bands)?;
    let env_upper = rel(upper[b].0, upper[b].1).0;
    let (env_unq, _) = rel(std::array::from_fn(|c| ef.truncation[b][c] + ef.deviation[b][c]), ef.norm2);

    // Core, transposed to map-major (view, channel) over texels.
    let mut core_logical = vec![0.0f32; nv * 3 * nt];
    for v in 0..nv {
        for t in 0..nt {
            for c in 0..3 {
                core_logical[(v * 3 + c) * nt + t] = tables.f_core[(v * nt + t) * 3 + c];
            }
        }
    }
    let core_norm: f64 = core_logical.iter().map(|x| (*x as f64).powi(2)).sum();
    let core_err = |p: &Packed| -> [f64; 3] {
        let mut num = [0.0; 3];
        for (m, (a, b)) in p.values.chunks(nt).zip(core_logical.chunks(nt)).enumerate() {
            num[m % 3] += a.iter().zip(b).map(|(x, y)| (*x as f64 - *y as f64).powi(2)).sum::<f64>();
        }
        num
    };
    let (core_q, core_added) = choose(opts.quant, core_shape, &core_logical, true, &|p: &Packed| {
        if core_norm > 0.0 { (core_err(p).iter().sum::<f64>() / core_norm).sqrt() } else { 0.0 }
    });
    let mut core_den = [0.0; 3];
    for (m, b) in core_logical.chunks(nt).enumerate() {
        core_den[m % 3] += b.iter().map(|y| (*y as f64).powi(2)).sum::<f64>();
    }
    let (core_rel, core_rgb) = rel(core_err(&core_q), core_den);

    let shell_bytes = (tables.f_shell.len() * 4) as u64;
    let core_bytes = (tables.f_core.len() * 4) as u64;
    let array = |name: &str, p: &Packed, e: f64| ArrayReport {
        name: name.into(),
        format: p.format,
        bytes: p.bytes() as u64,
        quantisation_rel_rms: e,
    };
    let component = |uncompressed: u64, rel_rms: f64, rgb: [f64; 3], unq: f64, arrays: Vec<ArrayReport>| {
        let bytes: u64 = arrays.iter().map(|a| a.bytes).sum();
        ComponentReport {
            bytes,
            uncompressed_bytes: uncompressed,
            ratio: uncompressed as f64 / bytes as f64,
            rel_rms,
            rel_rms_rgb: rgb,
            rel_rms_unquantised: unq,
            arrays,
        }
    };
    let local_r = component(
        shell_bytes,
        local_rel,
        local_rgb,
        local_unq,
        vec![array("shell_maps", &maps_q, maps_added), array("shell_weights", &weights_q, weights_added)],
    );
    let env_r = component(shell_bytes, env_rel, env_rgb, env_unq, vec![array("shell_sh", &sh_q, sh_added)]);
    let core_r = component(core_bytes, core_rel, core_rgb, 0.0, vec![array("core", &core_q, core_added)]);
    let report = Report::new(k, opts, env_upper, local_r, env_r, core_r);
    Ok(Compressed {
        texels,
        view_n,
        light_n,
        tile_mm: tables.tile_mm,
        source_id: source_id.map(str::to_string),
        channels: opts.channels,
        view_block: opts.view_block,
        k,
        bands: opts.bands,
        projection: opts.projection,
        maps: maps_q,
        weights: weights_q,
        sh: sh_q,
        core: core_q,
        f_back: tables.f_back.clone(),
        report,
        views: Hemisphere::new(view_n),
        lights,
        group_of,
    })
}

impl Compressed {
    /// Every buffer the renderer uploads, with its exact bytes, in the order
    /// `shell_maps`, `shell_weights`, `shell_sh`, `core`, each followed by its
    /// `.params`.
    pub fn uploads(&self) -> Vec<Upload<'_>> {
        let mut out = Vec::new();
        for (name, component, p) in [
            ("shell_maps", Component::LocalShell, &self.maps),
            ("shell_weights", Component::LocalShell, &self.weights),
            ("shell_sh", Component::EnvShell, &self.sh),
            ("core", Component::Core, &self.core),
        ] {
            out.push(Upload {
                name: name.into(),
                component,
                kind: UploadKind::Texels {
                    format: p.format,
                    width: p.shape.width,
                    height: p.shape.height,
                    layers: p.shape.layers(),
                },
                data: std::borrow::Cow::Borrowed(&p.texels),
            });
            out.push(Upload {
                name: format!("{name}.params"),
                component,
                kind: UploadKind::Params { maps: p.shape.maps() },
                data: std::borrow::Cow::Owned(p.param_bytes()),
            });
        }
        out
    }

    /// The view group of view sample `v` (its maps are those of that group).
    pub fn group_of(&self, v: usize) -> usize {
        self.group_of[v]
    }

    /// The view-direction hemisphere.
    pub fn views(&self) -> &Hemisphere {
        &self.views
    }

    /// The light-direction hemisphere.
    pub fn lights(&self) -> &Hemisphere {
        &self.lights
    }

    /// Texel count.
    pub fn texel_count(&self) -> usize {
        self.texels[0] * self.texels[1]
    }

    /// Reassembles a decoded asset's parts (the hemispheres and groups).
    pub(crate) fn assemble(mut self) -> Compressed {
        self.views = Hemisphere::new(self.view_n);
        self.lights = Hemisphere::new(self.light_n);
        self.group_of = local::view_groups(self.view_n, self.view_block).0;
        self
    }
}
