// Definitions shared by the passes of the SRTF renderer (`src/render/gpu.rs`
// mirrors every struct here with a `#[repr(C)]` type). The formulas are those
// of `srtf::compress::eval` and `srtf::render::cpu`, which the GPU tests
// compare with pixel by pixel: the hemisphere map and its lookups
// (bilinear, and piecewise linear from them: `linear_lookup`),
// the texel under a surface point, the local frame.

const PI: f32 = 3.14159265358979;
const SQRT2: f32 = 1.41421356237310;
// `srtf::hemisphere::WARP`.
const WARP: f32 = 0.8;
// Array formats (`srtf::compress::Format`).
const FMT_UNORM8: u32 = 0u;
const FMT_UNORM16: u32 = 1u;
const FMT_F16: u32 = 2u;
// Lights a frame may have (each with its own shadow-map layer).
const MAX_LIGHTS: u32 = 4u;

// A camera: exactly the rays of `srtf::reference::mesh::CameraRays`.
struct Camera {
    origin: vec4<f32>,
    right: vec4<f32>,
    up: vec4<f32>,
    forward: vec4<f32>,
    // x, y: half the view (mm, or tangents for a pinhole); z: 1 orthographic,
    // 0 perspective; w unused.
    half: vec4<f32>,
    // x: near, y: far (mm along forward), for the depth buffer only.
    depth: vec4<f32>,
    // xyz: the direction towards the eye used for shading when w is 1
    // (`FrameParams::shade_view`); otherwise the camera's own.
    shade_view: vec4<f32>,
}

// An orthographic light view for its shadow map.
struct ShadowView {
    origin: vec4<f32>,
    right: vec4<f32>,
    up: vec4<f32>,
    // xyz: forward (along the light's travel); w: depth range, mm.
    forward: vec4<f32>,
    // x: half extent, mm; y: depth bias, mm; z: normal offset, mm.
    half: vec4<f32>,
}

struct Light {
    // xyz: unit direction towards the light (world); w unused.
    direction: vec4<f32>,
    // rgb: E_perp.
    irradiance: vec4<f32>,
    shadow: ShadowView,
}

struct Frame {
    camera: Camera,
    // x: width, y: height, z: mode (0 local, 1 environment), w: lights.
    size: vec4<u32>,
    // x: shadows on, y: shadow-map side, z: per-vertex stride (vec4s), w:
    // vertices.
    flags: vec4<u32>,
    // x: core SH coefficients per vertex, y: environment mode: environment
    // coefficients used for the core; local mode: nodes of the core's
    // direction table per vertex (0: the SH answers lights), z: local light
    // coefficients (transfer rows), w: transfer columns used (environment
    // coefficients).
    counts: vec4<u32>,
    lights: array<Light, 4>,
}

struct Material {
    // x, y: texels; z: view grid side; w: light grid side.
    grid: vec4<u32>,
    // x: k, y: map channels, z: weight channels, w: shell SH coefficients.
    terms: vec4<u32>,
    // Formats of maps, weights, shell SH, core.
    formats: vec4<u32>,
    // Word offsets in the codes texture of the view taps' records (maps and
    // core), the weights and the shell SH; w unused. (`resolve.wgsl` takes
    // them as override constants.)
    code_base: vec4<u32>,
    // Offsets (vec4s into `layer_params`) of the per-layer scales and
    // offsets of maps, weights, shell SH, core.
    params: vec4<u32>,
    // Scalars per unit of maps, weights, shell SH, core.
    scalars: vec4<u32>,
    // Unused.
    misc: vec4<u32>,
    // x, y: tile size, mm.
    tile: vec4<f32>,
}

// Pixels per workgroup of the shading pass.
const COVERED_GROUP: u32 = 64u;

// The covered pixels' count (`compact.wgsl`): the first three words are
// the shading pass's indirect dispatch (workgroups x, y, z: the frame sets
// (0, 1, 1)), then the count. The pixels themselves, each as `y << 16 | x`,
// are a linear texture (`linear_texel`) of one word a texel, which the
// shading pass reads with texel fetches (a storage-buffer load is a per-lane
// loop on llvmpipe).
struct CoveredList {
    groups: atomic<u32>,
    one_y: u32,
    one_z: u32,
    count: atomic<u32>,
}

// Width of the textures that hold a linear array (the object's vertices,
// triangles and per-vertex shading): element i is texel (i % W, i / W). A
// power of two, so the split is a mask and a shift. On llvmpipe a texel
// fetch whose coordinates differ between lanes is a vectorised gather; a
// storage-buffer load is a loop over the lanes with a bounds check each.
const LINEAR_WIDTH: u32 = 4096u;

fn linear_texel(i: u32) -> vec2<u32> {
    return vec2<u32>(i % LINEAR_WIDTH, i / LINEAR_WIDTH);
}

// A vertex of the object, as the shading pass assembles it from its three
// texels (`resolve.wgsl`, `vertex`).
struct Vertex {
    position: vec4<f32>,
    normal: vec4<f32>,
    tangent: vec4<f32>,
    // xy: surface coordinates, mm.
    uv: vec4<f32>,
}

// Bilinear lookup on one axis of the hemisphere grid: two (node, weight).
struct Axis {
    i0: u32,
    w0: f32,
    i1: u32,
    w1: f32,
}

fn node(i: u32, n: u32) -> f32 {
    return -1.0 + f32(2u * i + 1u) / f32(n);
}

fn unwarp(a: f32) -> f32 {
    let h = WARP * 0.5 * PI;
    return asin(clamp(a, -1.0, 1.0) * sin(h)) / h;
}

// `srtf::hemisphere::hemisphere_to_square`, then unwarped.
fn hemisphere_grid(d: vec3<f32>) -> vec2<f32> {
    let z = min(abs(d.z), 1.0);
    let k = 1.0 / sqrt(1.0 + z);
    let x = d.x * k;
    let y = d.y * k;
    let x2 = x * x;
    let y2 = y * y;
    let r2 = 2.0 * SQRT2;
    let a = 0.5 * sqrt(max(2.0 + x2 - y2 + r2 * x, 0.0)) - 0.5 * sqrt(max(2.0 + x2 - y2 - r2 * x, 0.0));
    let b = 0.5 * sqrt(max(2.0 - x2 + y2 + r2 * y, 0.0)) - 0.5 * sqrt(max(2.0 - x2 + y2 - r2 * y, 0.0));
    return vec2<f32>(unwarp(clamp(a, -1.0, 1.0)), unwarp(clamp(b, -1.0, 1.0)));
}

// `Hemisphere::lookup_square` on one axis; `zero` selects `Edge::Zero`,
// otherwise `Edge::Linear`.
fn grid_axis(x: f32, n: u32, zero: bool) -> Axis {
    let first = node(0u, n);
    let last = node(n - 1u, n);
    if x <= first {
        if zero {
            return Axis(0u, clamp((x + 1.0) / (first + 1.0), 0.0, 1.0), 0u, 0.0);
        }
        if n > 1u {
            let t = (first - x) / (node(1u, n) - first);
            return Axis(0u, 1.0 + t, 1u, -t);
        }
        return Axis(0u, 1.0, 0u, 0.0);
    }
    if x >= last {
        if zero {
            return Axis(n - 1u, clamp((1.0 - x) / (1.0 - last), 0.0, 1.0), n - 1u, 0.0);
        }
        if n > 1u {
            let t = (x - last) / (last - node(n - 2u, n));
            return Axis(n - 1u, 1.0 + t, n - 2u, -t);
        }
        return Axis(n - 1u, 1.0, n - 1u, 0.0);
    }
    let u = (x + 1.0) * 0.5 * f32(n) - 0.5;
    let i = min(u32(max(floor(u), 0.0)), n - 2u);
    let t = clamp(u - f32(i), 0.0, 1.0);
    return Axis(i, 1.0 - t, i + 1u, t);
}

// The four (sample, weight) pairs of a lookup, as two vec4s.
struct Lookup {
    samples: vec4<u32>,
    weights: vec4<f32>,
}

fn hemisphere_lookup(d: vec3<f32>, n: u32, zero: bool) -> Lookup {
    let g = hemisphere_grid(d);
    let a = grid_axis(g.x, n, zero);
    let b = grid_axis(g.y, n, zero);
    return Lookup(
        vec4<u32>(b.i0 * n + a.i0, b.i0 * n + a.i1, b.i1 * n + a.i0, b.i1 * n + a.i1),
        vec4<f32>(a.w0 * b.w0, a.w1 * b.w0, a.w0 * b.w1, a.w1 * b.w1),
    );
}

// `srtf::hemisphere::linear_weights` as a lookup of three taps: the
// piecewise-linear lookup (the cell split along its anti-diagonal) from a
// bilinear one whose corners are ordered (`i0 <= i1`, `j0 <= j1`). Of the
// first and last corners only the one of larger bilinear weight keeps a
// weight (the other's is zero), and it becomes tap 0; taps 1 and 2 are the
// corners 1 and 2; the fourth weight is zero.
fn linear_lookup(l: Lookup) -> Lookup {
    let w = l.weights;
    let m = min(w.x, w.w);
    let first = l.samples[linear_first(w)];
    return Lookup(vec4<u32>(first, l.samples.y, l.samples.z, l.samples.x), vec4<f32>(abs(w.x - w.w), w.y + m, w.z + m, 0.0));
}

// The corner, 0 or 3, that keeps a weight in `linear_lookup`.
fn linear_first(w: vec4<f32>) -> u32 {
    return select(3u, 0u, w.x >= w.w);
}

// `srtf::core::radiance::texel_of`.
fn texel_of(uv: vec2<f32>, tile: vec2<f32>, texels: vec2<u32>) -> u32 {
    let f = uv / tile;
    let x = f - floor(f);
    let i = min(vec2<u32>(x * vec2<f32>(texels)), texels - vec2<u32>(1u));
    return i.y * texels.x + i.x;
}

// glam's `Vec3::any_orthonormal_vector`.
fn any_orthonormal(n: vec3<f32>) -> vec3<f32> {
    let s = select(-1.0, 1.0, n.z >= 0.0);
    let a = -1.0 / (s + n.z);
    let b = n.x * n.y * a;
    return vec3<f32>(b, s + n.y * n.y * a, -n.y);
}

// `srtf::core::radiance::local_frame`: tangent, bitangent, normal.
fn local_frame(n_in: vec3<f32>, t: vec4<f32>, fallback: vec3<f32>) -> mat3x3<f32> {
    var n = fallback;
    let l2 = dot(n_in, n_in);
    if l2 > 0.0 {
        n = n_in * inverseSqrt(l2);
    }
    var tan = t.xyz - n * dot(n, t.xyz);
    if dot(tan, tan) < 1e-12 {
        tan = any_orthonormal(n);
    }
    tan = normalize(tan);
    let sign = select(1.0, -1.0, t.w < 0.0);
    return mat3x3<f32>(tan, cross(n, tan) * sign, n);
}

fn to_local(frame: mat3x3<f32>, w: vec3<f32>) -> vec3<f32> {
    return vec3<f32>(dot(w, frame[0]), dot(w, frame[1]), dot(w, frame[2]));
}

// World point to the camera's clip space (see `Camera`).
fn camera_clip(c: Camera, p: vec3<f32>) -> vec4<f32> {
    let q = p - c.origin.xyz;
    let x = dot(q, c.right.xyz);
    let y = dot(q, c.up.xyz);
    let z = dot(q, c.forward.xyz);
    let near = c.depth.x;
    let far = c.depth.y;
    // A select, not a branch: the camera may be a uniform (see `raster.wgsl`).
    let ortho = c.half.z > 0.5;
    return vec4<f32>(x / c.half.x, y / c.half.y, select(far, 1.0, ortho) * (z - near) / (far - near), select(z, 1.0, ortho));
}

// World point to a light's shadow-map space: xy in [-1, 1], z depth in [0, 1].
fn shadow_clip(s: ShadowView, p: vec3<f32>) -> vec4<f32> {
    let q = p - s.origin.xyz;
    return vec4<f32>(dot(q, s.right.xyz) / s.half.x, dot(q, s.up.xyz) / s.half.x, dot(q, s.forward.xyz) / s.forward.w, 1.0);
}
