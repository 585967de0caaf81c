//! Truncated factorisation `A ~= W E^T` of a matrix given block by block:
//! `E` (columns x k) has orthonormal columns (the eigen-maps), `W = A E`
//! (rows x k) the weights, so the error of keeping `k` terms is the smallest
//! any rank-`k` approximation reaches (Eckart-Young) and the terms are nested.
//!
//! Method: the Gram matrix of the smaller side (`A A^T` or `A^T A`, in f64,
//! accumulated over blocks so that `A` itself is never held whole), its
//! self-adjoint eigendecomposition (faer), then `E` and `W` by one more pass
//! over the blocks. The Gram squares the singular values, so a component whose
//! singular value is below about `1e-8` of the largest loses its direction;
//! those carry under `1e-16` of the energy and are dropped (zero maps).

use super::CompressError;
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatRef, Par, Side};
use std::ops::Range;

/// The leading terms of a factorisation.
pub(crate) struct Factor {
    /// Eigen-maps, columns x k, orthonormal columns.
    pub maps: Mat<f64>,
    /// Weights `A E`, rows x k.
    pub weights: Mat<f64>,
    /// Squared singular values of `A`, descending, all `min(rows, cols)`.
    pub energy: Vec<f64>,
    /// `||A||_F^2`.
    pub norm2: f64,
}

/// Entries per block the factorisation asks for at once (f64: 32 MB).
const BLOCK_ENTRIES: usize = 4 << 20;

fn par() -> Par {
    faer::get_global_parallelism()
}

/// Factors the `rows x cols` matrix whose sub-blocks `block(rows, cols)`
/// returns, keeping `k` terms (those beyond `min(rows, cols)` are zero).
pub(crate) fn factor(
    rows: usize,
    cols: usize,
    k: usize,
    block: &(dyn Fn(Range<usize>, Range<usize>) -> Mat<f64> + Sync),
) -> Result<Factor, CompressError> {
    let kk = k.min(rows.min(cols));
    let (gram_rows, other) = if rows <= cols { (rows, cols) } else { (cols, rows) };
    let step = (BLOCK_ENTRIES / gram_rows.max(1)).clamp(1, other.max(1));
    let chunks: Vec<Range<usize>> = (0..other).step_by(step).map(|a| a..(a + step).min(other)).collect();
    // Gram of the smaller side.
    let mut g = Mat::<f64>::zeros(gram_rows, gram_rows);
    let mut norm2 = 0.0;
    for c in &chunks {
        let b = if rows <= cols { block(0..rows, c.clone()) } else { block(c.clone(), 0..cols).transpose().to_owned() };
        // b: gram_rows x chunk.
        norm2 += b.squared_norm_l2();
        matmul(&mut g, Accum::Add, b.as_ref(), b.transpose(), 1.0, par());
    }
    if !norm2.is_finite() {
        return Err(CompressError::NotFinite("the matrix to factor".into()));
    }
    let eig = g.self_adjoint_eigen(Side::Lower).map_err(|e| CompressError::Factorisation(format!("{e:?}")))?;
    let n = gram_rows;
    let s = eig.S().column_vector();
    // Descending order.
    let order: Vec<usize> = (0..n).rev().collect();
    let energy: Vec<f64> = order.iter().map(|&i| s[i].max(0.0)).collect();
    let top = energy.first().copied().unwrap_or(0.0);
    let keep: Vec<bool> = (0..k).map(|j| j < kk && energy[j] > 1e-16 * top && energy[j] > 0.0).collect();
    let u = eig.U();
    let mut maps = Mat::<f64>::zeros(cols, k);
    if rows > cols {
        // The Gram's eigenvectors are the maps.
        for j in 0..k {
            if keep[j] {
                for i in 0..cols {
                    maps[(i, j)] = u[(i, order[j])];
                }
            }
        }
    } else {
        // E = A^T U / sigma, column block by column block.
        let mut uk = Mat::<f64>::zeros(rows, k);
        for j in 0..k {
            if keep[j] {
                let inv = 1.0 / energy[j].sqrt();
                for i in 0..rows {
                    uk[(i, j)] = u[(i, order[j])] * inv;
                }
            }
        }
        for c in &chunks {
            let b = block(0..rows, c.clone());
            let mut e = maps.as_mut().subrows_mut(c.start, c.len());
            matmul(&mut e, Accum::Replace, b.transpose(), uk.as_ref(), 1.0, par());
        }
    }
    // Deterministic signs: every map sums to a non-negative value.
    for j in 0..k {
        let sum: f64 = (0..cols).map(|i| maps[(i, j)]).sum();
        if sum < 0.0 {
            for i in 0..cols {
                maps[(i, j)] = -maps[(i, j)];
            }
        }
    }
    let weights = project(rows, cols, maps.as_ref(), block);
    Ok(Factor { maps, weights, energy, norm2 })
}

/// `W = A E` for the block-given `A` (rows x cols) and `E` (cols x k).
pub(crate) fn project(
    rows: usize,
    cols: usize,
    maps: MatRef<'_, f64>,
    block: &(dyn Fn(Range<usize>, Range<usize>) -> Mat<f64> + Sync),
) -> Mat<f64> {
    let k = maps.ncols();
    let mut w = Mat::<f64>::zeros(rows, k);
    let step = (BLOCK_ENTRIES / cols.max(1)).clamp(1, rows.max(1));
    for a in (0..rows).step_by(step) {
        let r = a..(a + step).min(rows);
        let b = block(r.clone(), 0..cols);
        let mut out = w.as_mut().subrows_mut(r.start, r.len());
        matmul(&mut out, Accum::Replace, b.as_ref(), maps, 1.0, par());
    }
    w
}
