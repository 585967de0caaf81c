//! CPU rendering of an object with its uncompressed material: the SRTF
//! model's own answer for a view, before any compression or GPU step.
//!
//! Per pixel (paper Sec. 4, PHYSICS.md "Rendering"), for directional lights:
//! `L(x, w_v) = sum_l [f_shell(T(x), w_v, w'_l) V(x, w_l) + f_core(T(x), w_v) L_c(x, w_l)] E_l`
//! with `w_v`, `w'_l` in the local frame of `x`, bilinear lookups between
//! the sampled views (`Edge::Linear`) and lights (`Edge::Zero`), the texel
//! under `x` (nearest), `L_c` from the barycentric blend of the vertices' SH
//! coefficients evaluated at the object-frame light direction and clamped at
//! zero (SH ringing can dip below), and `V` a shadow ray against the mesh
//! (macro-scale self-shadowing; the paper ignores it). Each pixel averages
//! `s x s` stratified rays; `coverage` is the fraction that hit the object.
//!
//! It is the ground truth the GPU path is compared with for the model, and it
//! is what is compared with `srtf reference` to measure the model itself.

use glam::{DVec3, Vec3};
use rayon::prelude::*;

use super::{CoreLookup, ObjectAsset};
use crate::core::radiance::{ray_epsilon, surface_point, visible};
use crate::geom::bvh::Bvh;
use crate::hemisphere::{Edge, Hemisphere};
use crate::image_io::Image;
use crate::reference::DirectionalLight;
use crate::reference::mesh::CameraRays;
use crate::transport::material::Tables;

/// A rendered frame of the model.
#[derive(Clone, Debug)]
pub struct ModelFrame {
    /// Radiance per pixel (row 0 at the top).
    pub image: Image,
    /// Fraction of each pixel's rays that hit the object.
    pub coverage: Vec<f32>,
}

/// Options of the CPU model renderer.
#[derive(Clone, Copy, Debug)]
pub struct ModelOptions {
    /// Rays per pixel side (stratified).
    pub supersample: usize,
    /// Cast shadow rays for the shell term.
    pub shadows: bool,
    /// Include the core term.
    pub core: bool,
    /// Include the shell term.
    pub shell: bool,
}

impl Default for ModelOptions {
    fn default() -> Self {
        ModelOptions { supersample: 2, shadows: true, core: true, shell: true }
    }
}

/// Renders `object` (with its material `tables`) lit by `lights` (world
/// frame; `direction` towards the light, `irradiance` = `E_perp`).
pub fn render(
    object: &ObjectAsset,
    tables: &Tables,
    lights: &[DirectionalLight],
    rays: &CameraRays,
    width: usize,
    height: usize,
    opts: &ModelOptions,
) -> ModelFrame {
    let mesh = &object.mesh;
    let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
    let eps = ray_epsilon(mesh);
    let hv = Hemisphere::new(tables.settings.view_n);
    let hl = Hemisphere::new(tables.settings.light_n);
    let nt = tables.texels();
    let lights: Vec<(Vec3, [f64; 3], CoreLookup)> = lights
        .iter()
        .map(|l| {
            let w = l.direction.normalize_or(DVec3::Z);
            (w.as_vec3(), l.irradiance.map(f64::from), object.core_lookup(w))
        })
        .collect();
    let s = opts.supersample.max(1);
    let pixels: Vec<([f32; 3], f32)> = (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (col, row) = (p % width, p / width);
            let mut sum = [0.0f64; 3];
            let mut hits = 0usize;
            for sj in 0..s {
                for si in 0..s {
                    let sx = 2.0 * (col as f64 + (si as f64 + 0.5) / s as f64) / width as f64 - 1.0;
                    let sy = 1.0 - 2.0 * (row as f64 + (sj as f64 + 0.5) / s as f64) / height as f64;
                    let (o, d) = rays.ray(sx, sy);
                    // The first front-facing hit, as the reference's camera
                    // rays enter the object and the GPU's culling sees it.
                    let Some(hit) = bvh.intersect_front(o.as_vec3(), d.as_vec3(), 0.0, f32::INFINITY) else {
                        continue;
                    };
                    hits += 1;
                    let tri = hit.triangle as usize;
                    let x = surface_point(mesh, tri, hit.u, hit.v, tables.tile_mm, tables.settings.texels);
                    let mut wv = x.to_local(-d.as_vec3());
                    wv.z = wv.z.max(1e-3);
                    let views = hv.lookup(wv.normalize().as_dvec3(), Edge::Linear);
                    let [i0, i1, i2] = mesh.triangles[tri].map(|i| i as usize);
                    let b = [1.0 - hit.u - hit.v, hit.u, hit.v];
                    for (w_l, e, lookup) in &lights {
                        let mut rad = [0.0f64; 3];
                        let local = x.to_local(*w_l);
                        if opts.shell && local.z > 0.0 && (!opts.shadows || visible(&bvh, &x, *w_l, eps)) {
                            for (l, wl) in hl.lookup(local.as_dvec3(), Edge::Zero) {
                                if wl == 0.0 {
                                    continue;
                                }
                                for &(v, wvw) in &views {
                                    for c in 0..3 {
                                        rad[c] +=
                                            wl * wvw * tables.f_shell[tables.shell_index(l, v, x.texel, c)] as f64;
                                    }
                                }
                            }
                        }
                        if opts.core {
                            let mut lc = [0.0f64; 3];
                            for (vi, bw) in [i0, i1, i2].into_iter().zip(b) {
                                let at = object.core_at(vi, lookup);
                                for c in 0..3 {
                                    lc[c] += bw as f64 * at[c];
                                }
                            }
                            for c in 0..3 {
                                let fc: f64 = views
                                    .iter()
                                    .map(|&(v, w)| w * tables.f_core[(v * nt + x.texel) * 3 + c] as f64)
                                    .sum();
                                rad[c] += fc * lc[c].max(0.0);
                            }
                        }
                        for c in 0..3 {
                            sum[c] += rad[c] * e[c];
                        }
                    }
                }
            }
            let n = (s * s) as f64;
            ([(sum[0] / n) as f32, (sum[1] / n) as f32, (sum[2] / n) as f32], hits as f32 / n as f32)
        })
        .collect();
    let mut image = Image::filled(width, height, [0.0; 3]);
    let mut coverage = vec![0.0; width * height];
    for (p, (rgb, cov)) in pixels.into_iter().enumerate() {
        image.data[p] = rgb;
        coverage[p] = cov;
    }
    ModelFrame { image, coverage }
}

/// The model against `srtf reference` for one view: what was measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Comparison {
    /// Pixels fully covered in both images (compared).
    pub pixels: usize,
    /// Relative RMS of model vs reference per channel, over those pixels.
    pub relative_rms: [f64; 3],
    /// Ratio of the model's mean to the reference's mean, per channel.
    pub mean_ratio: [f64; 3],
    /// The reference's own relative RMS noise (standard errors over the mean).
    pub reference_noise: [f64; 3],
}

/// Renders the object with the model and the mesh reference (the object's
/// mesh filled with the homogeneous `medium`) and compares them over the
/// pixels both cover fully.
pub fn compare_with_reference(
    object: &ObjectAsset,
    tables: &Tables,
    medium: &crate::scene::HomogeneousCore,
    lights: &[DirectionalLight],
    camera: &crate::reference::mesh::MeshCamera,
    width: usize,
    height: usize,
    spec: &crate::scene::RenderSpec,
) -> Result<(Comparison, ModelFrame, crate::reference::mesh::MeshRenderOutput), crate::reference::ReferenceError> {
    let reference = crate::reference::mesh::MeshReference::from_mesh(&object.mesh, medium, lights, None)?;
    let rays = reference.camera_rays(camera, width as f64 / height as f64)?;
    let model = render(object, tables, lights, &rays, width, height, &ModelOptions::default());
    let out = reference.render(camera, width, height, spec, &|_| {}, &std::sync::atomic::AtomicBool::new(false))?;
    let mut num = [0.0f64; 3];
    let mut den = [0.0f64; 3];
    let mut se = [0.0f64; 3];
    let mut sums = [[0.0f64; 2]; 3];
    let mut pixels = 0;
    for p in 0..width * height {
        if model.coverage[p] < 1.0 || out.coverage[p] < 1.0 {
            continue;
        }
        pixels += 1;
        for c in 0..3 {
            let (a, b) = (model.image.data[p][c] as f64, out.mean.data[p][c] as f64);
            num[c] += (a - b).powi(2);
            den[c] += b * b;
            se[c] += (out.stderr.data[p][c] as f64).powi(2);
            sums[c][0] += a;
            sums[c][1] += b;
        }
    }
    let cmp = Comparison {
        pixels,
        relative_rms: std::array::from_fn(|c| (num[c] / den[c]).sqrt()),
        mean_ratio: std::array::from_fn(|c| sums[c][0] / sums[c][1]),
        reference_noise: std::array::from_fn(|c| (se[c] / den[c]).sqrt()),
    };
    Ok((cmp, model, out))
}
