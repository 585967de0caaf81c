//! The CPU twin of the GPU renderer: the same frame (see [`super`]) from
//! the same compressed formulas ([`Compressed::eval_local_taps`],
//! [`Compressed::eval_env_taps`], [`Compressed::eval_core_taps`], with the
//! renderer's lookups, in f64 from the
//! quantised values the GPU decodes), one ray through each pixel's centre.
//! The GPU tests compare with it pixel by pixel; it also records per pixel
//! which triangle the ray hit, and whether the texel under the hit is
//! ambiguous (the point lies within `1e-3` texel of a texel edge, where
//! f32 and f64 arithmetic may pick different texels).

use glam::Vec3;
use rayon::prelude::*;

use super::{Counts, FrameParams, Interpolation, Mode, RenderError, invalid};
use crate::compress::Compressed;
use crate::core::radiance::{ray_epsilon, surface_point, visible};
use crate::geom::bvh::Bvh;
use crate::image_io::Image;
use crate::object::{CoreLookup, ObjectAsset};

/// A CPU frame.
#[derive(Clone, Debug)]
pub struct CpuFrame {
    /// Linear radiance (row 0 at the top).
    pub image: Image,
    /// Per pixel, the front-facing triangle hit plus one (0: background; a
    /// ray passes through back faces, as the GPU's visibility pass culls
    /// them).
    pub triangle: Vec<u32>,
    /// Per pixel, whether the texel under the hit is ambiguous.
    pub ambiguous: Vec<bool>,
}

/// Renders `object` with `material` for `params` (shadows by shadow rays),
/// with the GPU renderer's default lookups ([`Interpolation::default`]).
pub fn render(object: &ObjectAsset, material: &Compressed, params: &FrameParams) -> Result<CpuFrame, RenderError> {
    render_with(object, material, params, Interpolation::default())
}

/// [`render`] with the lookups `interp`.
pub fn render_with(
    object: &ObjectAsset,
    material: &Compressed,
    params: &FrameParams,
    interp: Interpolation,
) -> Result<CpuFrame, RenderError> {
    let mesh = &object.mesh;
    let rays = params.check(mesh)?;
    if object.core_radiance.len() != mesh.positions.len() * object.core_bands().pow(2) * 3 {
        return Err(invalid("object", "core radiance does not match the vertex count"));
    }
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let eps = ray_epsilon(mesh);
    let counts = Counts::new(object.core_bands(), object.transfer_bands(), params.environment.as_ref());
    let (w, h) = (params.width as usize, params.height as usize);
    if object.core_table.len() != mesh.positions.len() * object.core_nodes() * 3 {
        return Err(invalid("object", "the core table does not match the vertex count"));
    }
    let lights: Vec<(Vec3, [f64; 3], CoreLookup)> = params
        .lights
        .iter()
        .map(|l| {
            let d = l.direction.normalize();
            (d.as_vec3(), l.irradiance.map(f64::from), object.core_lookup(d))
        })
        .collect();
    let env: Option<[Vec<f64>; 3]> = params.environment.as_ref().map(|e| e.coeffs.clone());
    let tile = material.tile_mm;
    let texels = material.texels;
    let pixels: Vec<([f32; 3], u32, bool)> = (0..w * h)
        .into_par_iter()
        .map(|p| {
            let (col, row) = (p % w, p / w);
            let sx = 2.0 * (col as f64 + 0.5) / w as f64 - 1.0;
            let sy = 1.0 - 2.0 * (row as f64 + 0.5) / h as f64;
            let (o, d) = rays.ray(sx, sy);
            let Some(hit) = bvh.intersect_front(o.as_vec3(), d.as_vec3(), 0.0, f32::INFINITY) else {
                return ([0.0; 3], 0, false);
            };
            let tri = hit.triangle as usize;
            let x = surface_point(mesh, tri, hit.u, hit.v, tile, texels);
            let idx = mesh.triangles[tri].map(|i| i as usize);
            let b = [1.0 - hit.u - hit.v, hit.u, hit.v].map(f64::from);
            let uv =
                mesh.uv_mm[idx[0]] * b[0] as f32 + mesh.uv_mm[idx[1]] * b[1] as f32 + mesh.uv_mm[idx[2]] * b[2] as f32;
            let ambiguous =
                [(uv.x as f64, tile[0], texels[0]), (uv.y as f64, tile[1], texels[1])].iter().any(|&(u, t, n)| {
                    let f = (u / t).rem_euclid(1.0) * n as f64;
                    let e = f - f.round();
                    e.abs() < 1e-3
                });
            let to_eye = params.shade_view.map_or(-d, |v| v.normalize());
            let mut wv = x.to_local(to_eye.as_vec3());
            wv.z = wv.z.max(1e-3);
            let wv = wv.normalize().as_dvec3();
            let fcore = material.eval_core_taps(x.texel, wv, interp.views);
            let mut rad = [0.0f64; 3];
            match params.mode {
                Mode::Local => {
                    for (w_l, e, lookup) in &lights {
                        let mut r = [0.0f64; 3];
                        let local = x.to_local(*w_l);
                        if local.z > 0.0 && (!params.shadows || visible(&bvh, &x, *w_l, eps)) {
                            r = material.eval_local_taps(x.texel, wv, local.as_dvec3(), interp.views, interp.lights);
                        }
                        let mut lc = [0.0f64; 3];
                        for (&vi, &bw) in idx.iter().zip(&b) {
                            // The GPU's vertex pass: f32 per vertex.
                            let at = object.core_at(vi, lookup);
                            for c in 0..3 {
                                lc[c] += bw * at[c] as f32 as f64;
                            }
                        }
                        for c in 0..3 {
                            rad[c] += (r[c] + fcore[c] * lc[c].max(0.0)) * e[c];
                        }
                    }
                }
                Mode::Environment => {
                    let env = env.as_ref().expect("checked: environment mode has an environment");
                    let mut local: [Vec<f64>; 3] = std::array::from_fn(|_| vec![0.0; counts.rows]);
                    let mut core = [0.0f64; 3];
                    for (&vi, &bw) in idx.iter().zip(&b) {
                        let m = &object.transfer[vi * counts.side * counts.side..(vi + 1) * counts.side * counts.side];
                        for i in 0..counts.rows {
                            for c in 0..3 {
                                let mut lv = 0.0f64;
                                for j in 0..counts.cols {
                                    lv += m[i * counts.side + j] as f64 * env[c][j];
                                }
                                // The GPU keeps each vertex's light vector in
                                // f16 (`vertex.wgsl`).
                                local[c][i] += bw * half::f16::from_f64(lv).to_f64();
                            }
                        }
                        let co = &object.core_radiance[vi * counts.core * 3..(vi + 1) * counts.core * 3];
                        for k in 0..counts.core_env {
                            for c in 0..3 {
                                core[c] += bw * co[k * 3 + c] as f64 * env[c][k];
                            }
                        }
                    }
                    let s = material.eval_env_taps(x.texel, wv, &local, interp.views);
                    for c in 0..3 {
                        rad[c] = s[c] + fcore[c] * core[c].max(0.0);
                    }
                }
            }
            (rad.map(|v| v as f32), hit.triangle + 1, ambiguous)
        })
        .collect();
    let mut image = Image::filled(w, h, [0.0; 3]);
    let mut triangle = vec![0; w * h];
    let mut ambiguous = vec![false; w * h];
    for (p, (rgb, t, a)) in pixels.into_iter().enumerate() {
        image.data[p] = rgb;
        triangle[p] = t;
        ambiguous[p] = a;
    }
    Ok(CpuFrame { image, triangle, ambiguous })
}
