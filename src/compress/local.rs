//! `f_shell` for local lighting: eigen-maps and weights by truncated SVD.
//!
//! Per view group `g` (one view, a block of neighbouring views, or all of
//! them) the samples of `f_shell` form a matrix with one row per (view of the
//! group, light[, channel]) and one column per (texel[, channel]), factored
//! as `W E^T` (the `svd` submodule); the maps `E` are shared by the group's views,
//! the weights `W` belong to each (view, light). [`Channels`] says where the
//! colour channel goes. Evaluation, for any of them:
//! `f_shell(t, v, l, c) = sum_j W[v][j * wc + c'][l] E[g(v)][j * mc + c''][t]`
//! with `c' = c` if `wc = 3` (else 0) and `c'' = c` if `mc = 3` (else 0).
//! No mean is subtracted (plain SVD, as the paper does): the first term plays
//! that role, and the sum stays a pure sum of products for the shader.

use super::svd::{self, Factor};
use super::{Channels, CompressError};
use crate::transport::material::Tables;
use faer::Mat;
use rayon::prelude::*;

/// The view groups of an `n x n` view grid cut into `b x b` blocks (in the
/// grid's `(i, j)` indices; edge blocks may be smaller). Returns the group of
/// each view and the views of each group.
pub fn view_groups(view_n: usize, block: usize) -> (Vec<usize>, Vec<Vec<usize>>) {
    let b = block.clamp(1, view_n.max(1));
    let per_side = view_n.div_ceil(b);
    let mut group_of = vec![0; view_n * view_n];
    let mut groups = vec![Vec::new(); per_side * per_side];
    for v in 0..view_n * view_n {
        let (i, j) = (v % view_n, v / view_n);
        let g = (j / b) * per_side + i / b;
        group_of[v] = g;
        groups[g].push(v);
    }
    (group_of, groups)
}

/// Map and weight channel counts `(mc, wc)` of a channel mode.
pub fn channel_counts(mode: Channels) -> (usize, usize) {
    match mode {
        Channels::Stacked => (1, 3),
        Channels::Joint => (3, 1),
        Channels::PerChannel => (3, 3),
    }
}

/// The unquantised factorisation of every group.
pub(crate) struct LocalFit {
    /// Terms kept.
    pub k: usize,
    /// Eigen-maps, map-major: unit `g`, scalar `j * mc + c`, over texels.
    pub maps: Vec<f32>,
    /// Weights, map-major: unit `v`, scalar `j * wc + c`, over lights.
    pub weights: Vec<f32>,
    /// Squared singular values of each factored matrix, descending.
    pub energy: Vec<Vec<f64>>,
    /// Sum of squares of `f_shell`.
    pub norm2: f64,
}

/// Dimensions shared by the local-shell routines.
#[derive(Clone, Copy)]
pub(crate) struct Dims {
    pub nl: usize,
    pub nv: usize,
    pub nt: usize,
    pub mc: usize,
    pub wc: usize,
}

impl Dims {
    pub fn of(t: &Tables, mode: Channels) -> Dims {
        let (mc, wc) = channel_counts(mode);
        Dims {
            nl: t.settings.light_n * t.settings.light_n,
            nv: t.settings.view_n * t.settings.view_n,
            nt: t.texels(),
            mc,
            wc,
        }
    }
}

/// The largest useful `k`: the largest rank any group's matrix can have.
pub(crate) fn max_rank(t: &Tables, mode: Channels, groups: &[Vec<usize>]) -> usize {
    let d = Dims::of(t, mode);
    rank_bound(mode, groups.iter().map(Vec::len).max().unwrap_or(1), d.nl, d.nt)
}

/// The largest rank of a group's matrix with `views` views, `nl` lights and
/// `nt` texels.
pub(crate) fn rank_bound(mode: Channels, views: usize, nl: usize, nt: usize) -> usize {
    let (rows, cols) = match mode {
        Channels::Stacked => (views * nl * 3, nt),
        Channels::Joint => (views * nl, nt * 3),
        Channels::PerChannel => (views * nl, nt),
    };
    rows.min(cols)
}

/// Factors every group, keeping `k` terms.
pub(crate) fn fit(t: &Tables, mode: Channels, groups: &[Vec<usize>], k: usize) -> Result<LocalFit, CompressError> {
    let d = Dims::of(t, mode);
    let (nl, nv, nt) = (d.nl, d.nv, d.nt);
    let f = &t.f_shell;
    let at = |l: usize, v: usize, tex: usize, c: usize| f[((l * nv + v) * nt + tex) * 3 + c] as f64;
    let mut maps = vec![0.0f32; groups.len() * k * d.mc * nt];
    let mut weights = vec![0.0f32; nv * k * d.wc * nl];
    let mut energy = Vec::new();
    let mut norm2 = 0.0;
    let factors = match mode {
        Channels::PerChannel => vec![Some(0), Some(1), Some(2)],
        _ => vec![None],
    };
    for (g, views) in groups.iter().enumerate() {
        for &channel in &factors {
            let (rows, cols) = match mode {
                Channels::Stacked => (views.len() * nl * 3, nt),
                Channels::Joint => (views.len() * nl, nt * 3),
                Channels::PerChannel => (views.len() * nl, nt),
            };
            let block = |r: std::ops::Range<usize>, cl: std::ops::Range<usize>| -> Mat<f64> {
                Mat::from_fn(r.len(), cl.len(), |i, j| {
                    let (row, col) = (r.start + i, cl.start + j);
                    match mode {
                        Channels::Stacked => {
                            let (c, vl) = (row % 3, row / 3);
                            at(vl % nl, views[vl / nl], col, c)
                        }
                        Channels::Joint => at(row % nl, views[row / nl], col / 3, col % 3),
                        Channels::PerChannel => at(row % nl, views[row / nl], col, channel.unwrap_or(0)),
                    }
                })
            };
            let Factor { maps: e, weights: w, energy: en, norm2: n2 } = svd::factor(rows, cols, k, &block)?;
            norm2 += n2;
            energy.push(en);
            let kk = e.ncols();
            for j in 0..kk {
                for col in 0..cols {
                    let (tex, s) = match mode {
                        Channels::Stacked => (col, j),
                        Channels::Joint => (col / 3, j * 3 + col % 3),
                        Channels::PerChannel => (col, j * 3 + channel.unwrap_or(0)),
                    };
                    maps[(g * k * d.mc + s) * nt + tex] = e[(col, j)] as f32;
                }
                for row in 0..rows {
                    let (v, l, s) = match mode {
                        Channels::Stacked => {
                            let (c, vl) = (row % 3, row / 3);
                            (views[vl / nl], vl % nl, j * 3 + c)
                        }
                        Channels::Joint => (views[row / nl], row % nl, j),
                        Channels::PerChannel => (views[row / nl], row % nl, j * 3 + channel.unwrap_or(0)),
                    };
                    weights[(v * k * d.wc + s) * nl + l] = w[(row, j)] as f32;
                }
            }
        }
    }
    Ok(LocalFit { k, maps, weights, energy, norm2 })
}

/// The relative truncation error of keeping `k` terms, from the spectra:
/// `sqrt(sum (||A||^2 - sum_{j<k} s_j^2) / sum ||A||^2)`.
pub(crate) fn truncation_error(fit: &LocalFit, k: usize) -> f64 {
    if fit.norm2 <= 0.0 {
        return 0.0;
    }
    let kept: f64 = fit.energy.iter().map(|e| e.iter().take(k).sum::<f64>()).sum();
    ((fit.norm2 - kept).max(0.0) / fit.norm2).sqrt()
}

/// The first `k` terms of `fit` (`k <= fit.k`), in the layout of a `k`-term fit.
pub(crate) fn truncate(fit: &LocalFit, d: Dims, units: usize, k: usize) -> (Vec<f32>, Vec<f32>) {
    let take = |src: &[f32], units: usize, ch: usize, len: usize| -> Vec<f32> {
        let mut out = Vec::with_capacity(units * k * ch * len);
        for u in 0..units {
            let start = u * fit.k * ch * len;
            out.extend_from_slice(&src[start..start + k * ch * len]);
        }
        out
    };
    (take(&fit.maps, units, d.mc, d.nt), take(&fit.weights, d.nv, d.wc, d.nl))
}

/// Reconstructs view `v`'s slice `[l][t][c]` from `k` terms of maps and weights
/// (layouts of [`LocalFit`]); `terms` limits the terms summed (`<= k`).
pub(crate) fn reconstruct_view(
    d: Dims,
    k: usize,
    terms: std::ops::Range<usize>,
    group: usize,
    v: usize,
    maps: &[f32],
    weights: &[f32],
    out: &mut [f64],
) {
    let (nl, nt) = (d.nl, d.nt);
    for l in 0..nl {
        for j in terms.clone() {
            let w: [f64; 3] = std::array::from_fn(|c| {
                let s = j * d.wc + if d.wc == 3 { c } else { 0 };
                weights[(v * k * d.wc + s) * nl + l] as f64
            });
            let row = &mut out[l * nt * 3..(l + 1) * nt * 3];
            if d.mc == 1 {
                let e = &maps[(group * k + j) * nt..(group * k + j + 1) * nt];
                for (tex, &x) in e.iter().enumerate() {
                    let x = x as f64;
                    row[tex * 3] += w[0] * x;
                    row[tex * 3 + 1] += w[1] * x;
                    row[tex * 3 + 2] += w[2] * x;
                }
            } else {
                for c in 0..3 {
                    let e = &maps[(group * k * 3 + j * 3 + c) * nt..(group * k * 3 + j * 3 + c + 1) * nt];
                    for (tex, &x) in e.iter().enumerate() {
                        row[tex * 3 + c] += w[c] * x as f64;
                    }
                }
            }
        }
    }
}

/// Per-channel `(sum (a - b)^2, sum b^2)`.
pub(crate) type Sums = ([f64; 3], [f64; 3]);

/// Per-channel sums `(sum (a - b)^2, sum b^2)` of the reconstruction from
/// `(maps, weights)` against each of `refs` (`f_shell` layout), after each
/// term `1..=k` (`steps[k - 1][ref]`), or only after all `k` (`all_steps`
/// false: one step).
pub(crate) fn errors(
    d: Dims,
    group_of: &[usize],
    k: usize,
    maps: &[f32],
    weights: &[f32],
    refs: &[&[f32]],
    all_steps: bool,
) -> Vec<Vec<Sums>> {
    let (nl, nv, nt) = (d.nl, d.nv, d.nt);
    let steps = if all_steps { k } else { 1 };
    let per_view: Vec<Vec<Vec<Sums>>> = (0..nv)
        .into_par_iter()
        .map(|v| {
            let mut out = vec![0.0f64; nl * nt * 3];
            let mut res = Vec::with_capacity(steps);
            for step in 0..steps {
                let terms = if all_steps { step..step + 1 } else { 0..k };
                reconstruct_view(d, k, terms, group_of[v], v, maps, weights, &mut out);
                let mut per_ref = Vec::with_capacity(refs.len());
                for r in refs {
                    let (mut num, mut den) = ([0.0; 3], [0.0; 3]);
                    for l in 0..nl {
                        let base = (l * nv + v) * nt * 3;
                        for i in 0..nt * 3 {
                            let b = r[base + i] as f64;
                            let e = out[l * nt * 3 + i] - b;
                            num[i % 3] += e * e;
                            den[i % 3] += b * b;
                        }
                    }
                    per_ref.push((num, den));
                }
                res.push(per_ref);
            }
            res
        })
        .collect();
    (0..steps)
        .map(|s| {
            (0..refs.len())
                .map(|r| {
                    let (mut num, mut den) = ([0.0; 3], [0.0; 3]);
                    for pv in &per_view {
                        for c in 0..3 {
                            num[c] += pv[s][r].0[c];
                            den[c] += pv[s][r].1[c];
                        }
                    }
                    (num, den)
                })
                .collect()
        })
        .collect()
}

/// Per-channel sum of squares of the reconstruction from `(maps, weights)`.
pub(crate) fn recon_norm2(d: Dims, group_of: &[usize], k: usize, maps: &[f32], weights: &[f32]) -> [f64; 3] {
    let parts: Vec<[f64; 3]> = (0..d.nv)
        .into_par_iter()
        .map(|v| {
            let mut out = vec![0.0f64; d.nl * d.nt * 3];
            reconstruct_view(d, k, 0..k, group_of[v], v, maps, weights, &mut out);
            let mut s = [0.0; 3];
            for (i, x) in out.iter().enumerate() {
                s[i % 3] += x * x;
            }
            s
        })
        .collect();
    let mut s = [0.0; 3];
    for p in parts {
        for c in 0..3 {
            s[c] += p[c];
        }
    }
    s
}
