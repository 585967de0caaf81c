// Shading pass of the SRTF renderer (deferred, one invocation per pixel):
// reads the triangle the visibility pass left, meets it with the pixel's
// ray for the barycentrics, rebuilds the
// surface point, its local frame and texel, and evaluates the compressed
// SRTF exactly as `srtf::compress::eval` does (piecewise linear, or
// bilinear, between the sampled views and lights of the hemisphere grid), with the per-vertex terms of
// `vertex.wgsl` interpolated barycentrically:
//   local:       sum_l [f_shell(t, w_v, w_l) V_l + f_core(t, w_v) max(0, L_c(w_l))] E_l
//   environment: sum_i c_i(t, w_v) (M_T L)_i + f_core(t, w_v) max(0, sum_k c_k L_k)
// It runs over the covered pixels only, as `compact.wgsl` lists them.
// Compressed arrays are the packed codes (`srtf::compress::quant`), fetched
// as texels of four words and decoded here: an unfiltered fetch, not a filtered
// sample of a texture format (on llvmpipe a filtered f16 sample cost about
// 30 ms a frame).
#import shared/render.wgsl

@group(0) @binding(0) var<storage, read> frame: Frame;
// The object's vertices (three texels each: position and u, normal and v,
// tangent), its triangles (the three vertex indices of triangle t in
// texel t) and the vertex pass's per-vertex terms (see `vertex.wgsl`), as
// linear textures
// (`linear_texel`): on llvmpipe these texel fetches are gathers, where the
// same loads from storage buffers were per-lane loops, about 50 words a
// pixel.
@group(0) @binding(1) var vertex_tex: texture_2d<f32>;
@group(0) @binding(2) var triangle_tex: texture_2d<u32>;
@group(0) @binding(3) var shading_tex: texture_2d<u32>;
@group(0) @binding(4) var vis_triangle: texture_2d<u32>;
@group(0) @binding(5) var shadow_maps: texture_depth_2d_array;
@group(0) @binding(6) var output: texture_storage_2d<rgba32float, write>;
@group(0) @binding(7) var covered_pixels: texture_2d<u32>;
// The list's first four words (`CoveredList`: the dispatch's three, then the
// length in w), copied after the compaction pass: a
// uniform, read only in arithmetic (llvmpipe compiles a variant of a shader
// per value of a uniform that steers control flow).
@group(0) @binding(9) var<uniform> covered_count: vec4<u32>;
// The same frame as a uniform, for the camera and the lights (see
// `raster.wgsl`); what steers control flow is read from `frame`.
@group(0) @binding(8) var<uniform> frame_u: Frame;

@group(1) @binding(0) var<storage, read> material: Material;
// The packed codes, one array after the other (each from a multiple of
// four words): the view taps' records (maps and core, `CODE_BASE_TAPS`),
// the weights where they are not in uniforms (`CODE_BASE_WEIGHTS`) and the
// shell SH (`CODE_BASE_SH`): a linear texture of four words a texel
// (`linear_texel`), read with texel fetches (gathers on llvmpipe, where
// storage-buffer loads were per-lane loops).
@group(1) @binding(1) var codes: texture_2d<u32>;
// Per RGBA layer of each array, its four maps' scales then their offsets:
// in a uniform buffer when they fit (`PARAMS_UNIFORM`; on llvmpipe a
// uniform load is a plain gather, a storage-buffer load a per-lane loop
// with a bounds check), else in a storage buffer. The other binding holds
// a placeholder.
const PARAMS_UNIFORM_ENTRIES: u32 = 4096u;
@group(1) @binding(2) var<uniform> layer_params_u: array<vec4<f32>, PARAMS_UNIFORM_ENTRIES>;
@group(1) @binding(3) var<storage, read> layer_params_s: array<vec4<f32>>;
// The weights' codes in uniform buffers, where they fit (`WEIGHTS_UNIFORM`;
// the codes buffer holds them otherwise). They are a small array (views x
// terms x lights, no texels) read by every view tap at every light tap, the
// bulk of a pixel's loads in local mode; on llvmpipe a storage-buffer load
// is a loop over the lanes with a bounds check per lane, a uniform load a
// plain gather. A view's weights come in blocks of four terms, each
// `WEIGHT_CHANNELS` RGBA layers (`slot`s: layer `q = p * WEIGHT_CHANNELS +
// slot` of block p). Entry `v * LIGHT_N^2 + l` of buffer `slot` holds the
// codes of view v at light sample l for every block, block p in components
// `p * words` on (`words` per RGBA texel of the format; so at most
// `4 / words` blocks). The slot is a constant where the shader asks for it,
// so the buffer is chosen at compile time. Unused bindings hold a
// placeholder.
const WEIGHT_UNIFORM_ENTRIES: u32 = 4096u;
@group(1) @binding(4) var<uniform> weights_u0: array<vec4<u32>, WEIGHT_UNIFORM_ENTRIES>;
@group(1) @binding(5) var<uniform> weights_u1: array<vec4<u32>, WEIGHT_UNIFORM_ENTRIES>;
@group(1) @binding(6) var<uniform> weights_u2: array<vec4<u32>, WEIGHT_UNIFORM_ENTRIES>;

// Taps of the lookups between sampled directions (`srtf::hemisphere::Taps`,
// the CPU twin's `Compressed::eval_*_taps`): 3 (piecewise linear on the
// grid's triangles, the default: `linear_lookup`), 4 (bilinear) or 1 (the
// sample of largest bilinear weight, carrying the lookup's total weight: a
// cheaper variant whose error `srtf bench render` reports).
override VIEW_TAPS: u32 = 4u;
override LIGHT_TAPS: u32 = 4u;

// The shading variant, fixed per pipeline like the layout below: the
// environment mode, else the local mode with or without shadow maps.
// llvmpipe runs both sides of a branch on a value read from a buffer (the
// lanes' masks decide what is kept), so with the mode a frame value the
// local frames paid for the environment's 24 fetches a pixel as well (local
// frames 23 % cheaper without), and the shadow test ran with shadows off.
override ENVIRONMENT: bool = false;
override SHADOWS: bool = false;
// The local frame's light count, fixed per pipeline too (`src/render/gpu.rs`
// builds the one-light pipelines with the material and the others when a
// frame first asks for them): the light loop unrolls, where a count loaded
// from `frame` was a per-lane loop of loads and kept the loop rolled.
// (Unrolling also needs naga's loop bounding off, which this file is
// compiled without: `srtf::gpu::shaders::module_counted_loops`. So every
// loop here must stay counted, `for (var i = ..; i < CONSTANT; i++)` with
// nothing else writing `i`, as the `shaders_validate` test checks.)
override LIGHTS: u32 = 1u;

// The material's layout (`Material`'s grid, terms, formats and scalars),
// fixed per pipeline: `src/render/gpu.rs` builds one per layout. llvmpipe
// runs every case of a switch and every side of a branch that steers on a
// value read from a buffer, and keeps loops over such counts rolled, with
// the per-pixel arrays indexed dynamically; with these constants the decode
// is one case, the loops unroll and the arrays become registers (local
// mode: 2.3x less CPU per frame).
override TEXELS_X: u32 = 1u;
override TEXELS_Y: u32 = 1u;
override VIEW_N: u32 = 1u;
override LIGHT_N: u32 = 1u;
// k, map channels, weight channels, shell SH coefficients.
override TERMS: u32 = 1u;
override MAP_CHANNELS: u32 = 1u;
override WEIGHT_CHANNELS: u32 = 1u;
override SH_COEFFS: u32 = 1u;
// Formats of maps, weights, shell SH, core (`FMT_*`).
override FMT_MAPS: u32 = 0u;
override FMT_WEIGHTS: u32 = 0u;
override FMT_SH: u32 = 0u;
override FMT_CORE: u32 = 0u;
// Scalars per unit of maps, weights, shell SH.
override MAP_SCALARS: u32 = 1u;
override WEIGHT_SCALARS: u32 = 1u;
override SH_SCALARS: u32 = 1u;
// Word offsets of the arrays' codes in `codes` (the view taps' records,
// the weights, the shell SH), and the first entries of the four arrays'
// scales and offsets in `layer_params` (`Material::params`): constants
// too, since every storage-buffer load, even of one value for all lanes, is
// a per-lane loop on llvmpipe.
override CODE_BASE_TAPS: u32 = 0u;
override CODE_BASE_WEIGHTS: u32 = 0u;
override CODE_BASE_SH: u32 = 0u;
override PARAMS_MAPS: u32 = 0u;
override PARAMS_WEIGHTS: u32 = 0u;
override PARAMS_SH: u32 = 0u;
override PARAMS_CORE: u32 = 0u;
// Side of the view blocks that share one set of maps
// (`srtf::compress::local::view_groups`).
override VIEW_BLOCK: u32 = 1u;
// Whether the scales and offsets are in `layer_params_u`.
override PARAMS_UNIFORM: bool = false;
// Whether the weights' codes are in `weights_u*`.
override WEIGHTS_UNIFORM: bool = false;
// Bit a set: every value of array a (0 maps, 1 weights, 2 shell SH, 3 core)
// is its decoded code (an f16 or f32 array with scale 1 and offset 0), so
// its scales and offsets are not loaded: they are per view, and a load
// whose index differs between lanes is a gather (the parameters were about
// 16 % of a local frame).
override PARAMS_IDENTITY: u32 = 0u;
// The material's tile, mm (`Material::tile`), for the texel under a point:
// constants like the layout, not loads from `material` (a storage-buffer
// load is a per-lane loop on llvmpipe).
override TILE_X: f32 = 1.0;
override TILE_Y: f32 = 1.0;

fn identity(a: u32) -> bool {
    return ((PARAMS_IDENTITY >> a) & 1u) == 1u;
}

fn nearest(l: Lookup) -> Lookup {
    let best = best_corner(l.weights);
    let total = l.weights.x + l.weights.y + l.weights.z + l.weights.w;
    return Lookup(vec4<u32>(l.samples[best], 0u, 0u, 0u), vec4<f32>(total, 0.0, 0.0, 0.0));
}

// The corner of largest weight.
fn best_corner(w: vec4<f32>) -> u32 {
    var best = 0u;
    for (var c = 1u; c < 4u; c++) {
        if w[c] > w[best] {
            best = c;
        }
    }
    return best;
}

// The view lookup as a block of the view grid: the four samples are the
// corners of the 2 x 2 block whose first sample is view (bi, ai) (`base`,
// its index among the `max(n - 1, 1)^2` blocks), in the order of a
// `Lookup` (corner `c` is view (bi + c / 2, ai + c % 2), clamped to the
// grid), which is how the view taps' records are laid out
// (`src/render/gpu.rs`, `tap_records`): one record holds the core and the
// maps of the four views of a block at a texel, so that a pixel's view taps
// read a few adjacent texels instead of one texel per tap and array, each in
// a different view's region of the codes. Tap `c` reads corner `corners[c]`
// with weight `weights[c]`: the bilinear lookup's four (corner c, weight
// c), or the nearest variant's one (the corner of largest weight, carrying
// the lookup's total weight).
struct Taps {
    base: u32,
    samples: vec4<u32>,
    corners: vec4<u32>,
    weights: vec4<f32>,
}

fn view_taps(d: vec3<f32>) -> Taps {
    let n = VIEW_N;
    let g = hemisphere_grid(d);
    let a = ordered(grid_axis(g.x, n, false));
    let b = ordered(grid_axis(g.y, n, false));
    let l = Lookup(
        vec4<u32>(b.i0 * n + a.i0, b.i0 * n + a.i1, b.i1 * n + a.i0, b.i1 * n + a.i1),
        vec4<f32>(a.w0 * b.w0, a.w1 * b.w0, a.w0 * b.w1, a.w1 * b.w1),
    );
    let base = b.i0 * max(n - 1u, 1u) + a.i0;
    if VIEW_TAPS == 1u {
        let total = l.weights.x + l.weights.y + l.weights.z + l.weights.w;
        return Taps(base, l.samples, vec4<u32>(best_corner(l.weights), 0u, 0u, 0u), vec4<f32>(total, 0.0, 0.0, 0.0));
    }
    if VIEW_TAPS == 3u {
        // Tap 0 is corner 0 or 3 (per lane: its record offsets are not
        // constants, so its fetches do not merge with the others'); taps 1
        // and 2 are corners 1 and 2.
        let t = linear_lookup(l);
        return Taps(base, l.samples, vec4<u32>(linear_first(l.weights), 1u, 2u, 0u), t.weights);
    }
    return Taps(base, l.samples, vec4<u32>(0u, 1u, 2u, 3u), l.weights);
}

// An axis of a lookup with its two samples in increasing order (the
// extrapolating edge case names the last sample first); the bilinear sum
// does not depend on the order.
fn ordered(a: Axis) -> Axis {
    if a.i0 > a.i1 {
        return Axis(a.i1, a.w1, a.i0, a.w0);
    }
    return a;
}

// Up to 32 terms x 3 channels.
const MAX_SCALARS: u32 = 96u;

// Layer `q` (an RGBA texel of codes, before scale and offset) of record
// (`unit`, `i`) of array `a` (1 weights, 2 shell SH; `i` the texel, or
// the light sample of the weights; the maps and the core are in the view
// taps' records, `tap_layer`). A record holds the
// unit's layers at one domain index, one after the other
// (`src/render/gpu.rs`, `records`), `words(f)` words each, so the layers a
// pixel reads together share texels of the codes texture: the fetches of
// one texel for several layers are the same expression, which the
// compiler merges (in unorm8, four layers a fetch). A unorm code comes as
// its integer: its 1 / (2^bits - 1) is folded into the array's scales at
// upload, since llvmpipe turns `unpack4x8unorm` into a division per value
// (`vdivps` was 8 % of the shading pass's samples under perf); f16 and f32
// decode as the hardware would.
fn fetch(a: u32, unit: u32, i: u32, q: u32) -> vec4<f32> {
    var f = FMT_SH;
    var base = CODE_BASE_SH;
    var layers = (SH_SCALARS + 3u) / 4u;
    var domain = TEXELS_X * TEXELS_Y;
    if a == 1u {
        f = FMT_WEIGHTS;
        base = CODE_BASE_WEIGHTS;
        layers = (WEIGHT_SCALARS + 3u) / 4u;
        domain = LIGHT_N * LIGHT_N;
    }
    let n = words(f);
    let size = layers * n;
    // The record's first word is word `s` of texel `t0`.
    let o = base + (unit * domain + i) * size;
    let t0 = o / 4u;
    let s = o % 4u;
    // `base` is a multiple of four, so `s` is a multiple of the largest
    // power of two (up to 4) dividing `size`: at most `s_max` (0 for a
    // record of whole texels).
    var s_max = 3u;
    if size % 4u == 0u {
        s_max = 0u;
    } else if size % 2u == 0u {
        s_max = 2u;
    }
    return record_layer(f, t0, s, q * n, s_max);
}

// The RGBA layer of format `f` whose first word is word `k` of the record
// whose first word is word `s <= s_max` of texel `t0` (see `record_word`).
fn record_layer(f: u32, t0: u32, s: u32, k: u32, s_max: u32) -> vec4<f32> {
    let n = words(f);
    var w = vec4<u32>(record_word(t0, s, k, s_max), 0u, 0u, 0u);
    if n > 1u {
        w.y = record_word(t0, s, k + 1u, s_max);
    }
    if n > 2u {
        w.z = record_word(t0, s, k + 2u, s_max);
        w.w = record_word(t0, s, k + 3u, s_max);
    }
    return decode(f, w);
}

// Words of a view taps' record (`tap_records` in `src/render/gpu.rs`): the
// four corners' core layers (`words(FMT_CORE)` words each), then the four
// corners' map layers (`(MAP_SCALARS + 3) / 4` layers of
// `words(FMT_MAPS)` words each), padded to whole texels.
fn tap_words() -> u32 {
    let ml = (MAP_SCALARS + 3u) / 4u;
    return (4u * words(FMT_CORE) + 4u * ml * words(FMT_MAPS) + 3u) / 4u * 4u;
}

// The first texel of block `base`'s record at `texel`.
fn tap_record(base: u32, texel: u32) -> u32 {
    return CODE_BASE_TAPS / 4u + (base * TEXELS_X * TEXELS_Y + texel) * (tap_words() / 4u);
}

// The RGBA layer of format `f` whose first word is word `k` of the record
// from texel `t0`. With `k` a constant (the bilinear taps, and taps 1 and
// 2 of the piecewise-linear lookup, once the loops unroll) the fetches of
// one texel for several layers and corners are the same expression, which
// the compiler merges: in unorm8 at k = 8 the core and the maps of the
// four bilinear view taps are three fetches. (A tap record starts on a
// whole texel; the `k` of the nearest variant's tap, and of the linear
// lookup's tap 0, corner 0 or 3, varies per lane, which `record_word`
// serves with `s_max = 0` as well.)
fn tap_layer(f: u32, t0: u32, k: u32) -> vec4<f32> {
    return record_layer(f, t0, 0u, k, 0u);
}

// Word `k` of the record whose first word is word `s <= s_max` of texel
// `t0` (`k` and `s_max` constants where the loops unroll: the candidate
// texels are the same fetches for every word of the record, and a texel
// no lane can need is not fetched; `s` is per lane, so the choice is a
// select, not a branch).
fn record_word(t0: u32, s: u32, k: u32, s_max: u32) -> u32 {
    let lo = textureLoad(codes, linear_texel(t0 + k / 4u), 0);
    if s_max == 0u {
        return lo[k % 4u];
    }
    let c = s + k % 4u;
    if k % 4u + s_max < 4u {
        return lo[min(c, 3u)];
    }
    let hi = textureLoad(codes, linear_texel(t0 + k / 4u + 1u), 0);
    return select(lo[min(c, 3u)], hi[c & 3u], c >= 4u);
}

// Words per RGBA texel of format `f`.
fn words(f: u32) -> u32 {
    if f == FMT_UNORM8 {
        return 1u;
    }
    if f == FMT_UNORM16 || f == FMT_F16 {
        return 2u;
    }
    return 4u;
}

// An RGBA texel of format `f` from its words (`words(f)` of them, first).
fn decode(f: u32, w: vec4<u32>) -> vec4<f32> {
    switch f {
        case 0u: {
            return vec4<f32>((vec4<u32>(w.x) >> vec4<u32>(0u, 8u, 16u, 24u)) & vec4<u32>(0xffu));
        }
        case 1u: {
            return vec4<f32>((w.xxyy >> vec4<u32>(0u, 16u, 0u, 16u)) & vec4<u32>(0xffffu));
        }
        case 2u: {
            return vec4<f32>(unpack2x16float(w.x), unpack2x16float(w.y));
        }
        default: {
            return bitcast<vec4<f32>>(w);
        }
    }
}

// Word c of entry e of weight buffer b (b a constant where it is called):
// one word, not the entry's four (llvmpipe gathers what is loaded).
fn weight_word(b: u32, e: u32, c: u32) -> u32 {
    switch b {
        case 0u: {
            return weights_u0[e][c];
        }
        case 1u: {
            return weights_u1[e][c];
        }
        default: {
            return weights_u2[e][c];
        }
    }
}

// The weights' RGBA layer `p * WEIGHT_CHANNELS + slot` of view v at light
// sample l (codes).
fn fetch_weight(v: u32, p: u32, slot: u32, l: u32) -> vec4<f32> {
    if !WEIGHTS_UNIFORM {
        return fetch(1u, v, l, p * WEIGHT_CHANNELS + slot);
    }
    let n = words(FMT_WEIGHTS);
    let e = v * LIGHT_N * LIGHT_N + l;
    let c = p * n;
    var w = vec4<u32>(weight_word(slot, e, c), 0u, 0u, 0u);
    if n > 1u {
        w.y = weight_word(slot, e, c + 1u);
    }
    if n > 2u {
        w.z = weight_word(slot, e, c + 2u);
        w.w = weight_word(slot, e, c + 3u);
    }
    return decode(FMT_WEIGHTS, w);
}

// Scales and offsets of the four maps in RGBA layer `layer` of the array
// whose entries start at `base` (in `layer_params`).
fn layer_param(i: u32) -> vec4<f32> {
    if PARAMS_UNIFORM {
        return layer_params_u[i];
    }
    return layer_params_s[i];
}

fn scales(base: u32, layer: u32) -> vec4<f32> {
    return layer_param(base + 2u * layer);
}

fn offsets(base: u32, layer: u32) -> vec4<f32> {
    return layer_param(base + 2u * layer + 1u);
}

// f_core at view sample v, corner `corner` of the view taps' record from
// texel `t0`, RGB (one layer per view).
fn core_at(t0: u32, corner: u32, v: u32) -> vec3<f32> {
    let code = tap_layer(FMT_CORE, t0, corner * words(FMT_CORE));
    if identity(3u) {
        return code.xyz;
    }
    return (offsets(PARAMS_CORE, v) + scales(PARAMS_CORE, v) * code).xyz;
}

// Four terms of one side of a product (weights or maps) from its RGBA
// layers: column j is term j's RGB. A three-channel side packs four terms
// in three layers (scalar 3 j + c), a one-channel side in one layer (its
// value serves the three channels). Lanes beyond a unit's scalars are zero
// (zero codes, zero scale and offset), so a partial block adds nothing.
fn terms4(l0: vec4<f32>, l1: vec4<f32>, l2: vec4<f32>, channels: u32) -> mat4x3<f32> {
    if channels == 3u {
        return mat4x3<f32>(l0.xyz, vec3<f32>(l0.w, l1.xy), vec3<f32>(l1.zw, l2.x), l2.yzw);
    }
    return mat4x3<f32>(vec3<f32>(l0.x), vec3<f32>(l0.y), vec3<f32>(l0.z), vec3<f32>(l0.w));
}

// sum_j a_j * b_j (RGB) over the four terms.
fn dot_terms(a: mat4x3<f32>, b: mat4x3<f32>) -> vec3<f32> {
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
}

// RGBA layer `q = p * WEIGHT_CHANNELS + slot` of view v's weights,
// interpolated between the light samples of `ls`, then each map's scale and
// offset (affine per map, so the bilinear sum commutes with it; `wsum` is
// the lookup's total weight). Zero beyond the unit's layers.
fn weight_layer(v: u32, p: u32, slot: u32, ls: Lookup, wsum: f32) -> vec4<f32> {
    let wl = (WEIGHT_SCALARS + 3u) / 4u;
    let q = p * WEIGHT_CHANNELS + slot;
    if q >= wl {
        return vec4<f32>(0.0);
    }
    var acc = ls.weights.x * fetch_weight(v, p, slot, ls.samples.x);
    if LIGHT_TAPS >= 3u {
        acc += ls.weights.y * fetch_weight(v, p, slot, ls.samples.y)
            + ls.weights.z * fetch_weight(v, p, slot, ls.samples.z);
    }
    if LIGHT_TAPS == 4u {
        acc += ls.weights.w * fetch_weight(v, p, slot, ls.samples.w);
    }
    if identity(1u) {
        return acc;
    }
    return offsets(PARAMS_WEIGHTS, v * wl + q) * wsum + scales(PARAMS_WEIGHTS, v * wl + q) * acc;
}

// RGBA layer q of group g's maps, those of corner `corner` of the view
// taps' record from texel `t0`; zero beyond the unit's layers.
fn map_layer(g: u32, q: u32, t0: u32, corner: u32) -> vec4<f32> {
    let ml = (MAP_SCALARS + 3u) / 4u;
    if q >= ml {
        return vec4<f32>(0.0);
    }
    let wm = words(FMT_MAPS);
    let code = tap_layer(FMT_MAPS, t0, 4u * words(FMT_CORE) + (corner * ml + q) * wm);
    if identity(0u) {
        return code;
    }
    return offsets(PARAMS_MAPS, g * ml + q) + scales(PARAMS_MAPS, g * ml + q) * code;
}

// The local shell term at view sample v (corner `corner` of the view taps'
// record from texel `t0`) for the light lookup `ls`:
// sum_l a_l sum_j W[v][j][l] E[g(v)][j][t], RGB, four terms at a time
// (no per-pixel arrays: llvmpipe keeps those in memory and indexes them
// lane by lane).
fn shell_local_at(t0: u32, corner: u32, v: u32, ls: Lookup) -> vec3<f32> {
    let wsum = ls.weights.x + ls.weights.y + ls.weights.z + ls.weights.w;
    let per_side = (VIEW_N + VIEW_BLOCK - 1u) / VIEW_BLOCK;
    let g = (v / VIEW_N / VIEW_BLOCK) * per_side + (v % VIEW_N) / VIEW_BLOCK;
    var out = vec3<f32>(0.0);
    for (var p = 0u; p < (TERMS + 3u) / 4u; p++) {
        let w0 = weight_layer(v, p, 0u, ls, wsum);
        var w1 = vec4<f32>(0.0);
        var w2 = vec4<f32>(0.0);
        if WEIGHT_CHANNELS == 3u {
            w1 = weight_layer(v, p, 1u, ls, wsum);
            w2 = weight_layer(v, p, 2u, ls, wsum);
        }
        let mq = p * MAP_CHANNELS;
        let e0 = map_layer(g, mq, t0, corner);
        var e1 = vec4<f32>(0.0);
        var e2 = vec4<f32>(0.0);
        if MAP_CHANNELS == 3u {
            e1 = map_layer(g, mq + 1u, t0, corner);
            e2 = map_layer(g, mq + 2u, t0, corner);
        }
        out += dot_terms(terms4(w0, w1, w2, WEIGHT_CHANNELS), terms4(e0, e1, e2, MAP_CHANNELS));
    }
    return out;
}

// RGBA layer q of view v's shell SH coefficients at `texel`; zero beyond
// the unit's layers.
fn sh_layer(v: u32, q: u32, texel: u32) -> vec4<f32> {
    let sl = (SH_SCALARS + 3u) / 4u;
    if q >= sl {
        return vec4<f32>(0.0);
    }
    let code = fetch(2u, v, texel, q);
    if identity(2u) {
        return code;
    }
    return offsets(PARAMS_SH, v * sl + q) + scales(PARAMS_SH, v * sl + q) * code;
}

// Texel `k` of the vertex pass's terms at the pixel (the three vertices'
// texels `v * stride + k` blended barycentrically), f32.
fn shading_blend(k: u32, i0: u32, i1: u32, i2: u32, b: vec3<f32>, stride: u32) -> vec4<f32> {
    return shading_texel(i0 * stride + k) * b.x + shading_texel(i1 * stride + k) * b.y
        + shading_texel(i2 * stride + k) * b.z;
}

// Texel `i` (`v * stride + k`: vertex v's texel k) of the vertex pass's
// terms, f32 (a local-mode term or the environment's core term).
fn shading_texel(i: u32) -> vec4<f32> {
    return bitcast<vec4<f32>>(textureLoad(shading_tex, linear_texel(i), 0));
}

// Rows `4 blk` to `4 blk + 3` of vertex v's local light vector (RGB each),
// from the f16 halves `vertex.wgsl` writes: block `blk` is words `6 (blk %
// 2)` to `6 (blk % 2) + 5` of the three texels from `v * stride + 3 (blk /
// 2)`, two fetches whichever half (the choice a select: `blk` is a loop
// counter).
fn light_block(v: u32, blk: u32, stride: u32) -> mat4x3<f32> {
    let at = v * stride + 3u * (blk / 2u);
    let odd = blk % 2u == 1u;
    let mid = textureLoad(shading_tex, linear_texel(at + 1u), 0);
    let end = textureLoad(shading_tex, linear_texel(at + select(0u, 2u, odd)), 0);
    let w = select(end, vec4<u32>(mid.zw, end.xy), odd);
    let w45 = select(mid.xy, end.zw, odd);
    let u0 = unpack2x16float(w.x);
    let u1 = unpack2x16float(w.y);
    let u2 = unpack2x16float(w.z);
    let u3 = unpack2x16float(w.w);
    let u4 = unpack2x16float(w45.x);
    let u5 = unpack2x16float(w45.y);
    return mat4x3<f32>(
        vec3<f32>(u0, u1.x),
        vec3<f32>(u1.y, u2),
        vec3<f32>(u3, u4.x),
        vec3<f32>(u4.y, u5),
    );
}

// The same texel's RGB: a local-mode term (texel `l * vertices + v`: light
// l of vertex v).
fn shading_at(i: u32) -> vec3<f32> {
    return shading_texel(i).xyz;
}

// Vertex v of the object.
fn vertex(v: u32) -> Vertex {
    let a = textureLoad(vertex_tex, linear_texel(3u * v), 0);
    let b = textureLoad(vertex_tex, linear_texel(3u * v + 1u), 0);
    let t = textureLoad(vertex_tex, linear_texel(3u * v + 2u), 0);
    return Vertex(vec4<f32>(a.xyz, 1.0), vec4<f32>(b.xyz, 0.0), t, vec4<f32>(a.w, b.w, 0.0, 0.0));
}

// Whether light `l` reaches the world point `p` (normal offset along the
// geometric normal, then a single depth comparison).
fn lit(l: u32, p: vec3<f32>, n_geom: vec3<f32>) -> bool {
    let light = frame_u.lights[l];
    if dot(light.direction.xyz, n_geom) <= 0.0 {
        return false;
    }
    let s = light.shadow;
    let q = shadow_clip(s, p + n_geom * s.half.z);
    let side = frame_u.flags.y;
    let uv = vec2<f32>(0.5 * (q.x + 1.0), 0.5 * (1.0 - q.y)) * f32(side);
    if any(uv < vec2<f32>(0.0)) || any(uv >= vec2<f32>(f32(side))) {
        return true;
    }
    let depth = textureLoad(shadow_maps, vec2<u32>(uv), l, 0);
    return q.z - s.half.y / s.forward.w <= depth;
}

struct Ray {
    origin: vec3<f32>,
    dir: vec3<f32>,
}

// The camera ray through the centre of pixel `id` (row 0 at the top), as
// `srtf::render::cpu` casts it (`CameraRays::ray`): the inverse of
// `camera_clip`. Selects, not branches, on the uniform's values.
fn pixel_ray(c: Camera, id: vec2<u32>, size: vec2<u32>) -> Ray {
    let s = vec2<f32>(2.0 * (f32(id.x) + 0.5) / f32(size.x) - 1.0, 1.0 - 2.0 * (f32(id.y) + 0.5) / f32(size.y));
    let off = c.right.xyz * (s.x * c.half.x) + c.up.xyz * (s.y * c.half.y);
    let ortho = c.half.z > 0.5;
    return Ray(c.origin.xyz + select(vec3<f32>(0.0), off, ortho), select(c.forward.xyz + off, c.forward.xyz, ortho));
}

// Barycentrics of the point where ray `r` meets the plane of triangle
// (a, b, c): the three edge functions `dot(d, cross(q_j - o, q_k - o))`
// over their sum, as the CPU's watertight test normalises them
// (`srtf::geom::bvh`). The origin is first moved along the ray to the
// foot of a's perpendicular (the edge functions do not change, and the
// vectors they cross become as short as the triangle, not as long as the
// camera's distance). An edge-on triangle (sum zero) gets its centroid.
fn ray_barycentrics(r: Ray, a: vec3<f32>, b: vec3<f32>, c: vec3<f32>) -> vec3<f32> {
    let o = r.origin + r.dir * (dot(a - r.origin, r.dir) / dot(r.dir, r.dir));
    let pa = a - o;
    let pb = b - o;
    let pc = c - o;
    let w = vec3<f32>(dot(r.dir, cross(pb, pc)), dot(r.dir, cross(pc, pa)), dot(r.dir, cross(pa, pb)));
    let sum = w.x + w.y + w.z;
    return select(vec3<f32>(1.0 / 3.0), w / sum, sum != 0.0);
}

// One invocation per covered pixel of `covered` (the visibility pass
// cleared the background).
@compute @workgroup_size(COVERED_GROUP, 1, 1)
fn cs_main(@builtin(global_invocation_id) gid: vec3<u32>) {
    // The dispatch's last workgroup may pass the list's end: those lanes
    // shade its last pixel again (the same value to the same pixel), where a
    // test of the count read from a storage buffer was a per-lane loop and
    // a masked return that saved nothing.
    let packed = textureLoad(covered_pixels, linear_texel(min(gid.x, covered_count.w - 1u)), 0).x;
    let id = vec2<u32>(packed & 0xffffu, packed >> 16u);
    let tri = textureLoad(vis_triangle, id.xy, 0).x;
    let t = tri - 1u;
    let corners = textureLoad(triangle_tex, linear_texel(t), 0);
    let i0 = corners.x;
    let i1 = corners.y;
    let i2 = corners.z;
    let v0 = vertex(i0);
    let v1 = vertex(i1);
    let v2 = vertex(i2);
    let b = ray_barycentrics(pixel_ray(frame_u.camera, id, frame_u.size.xy), v0.position.xyz, v1.position.xyz, v2.position.xyz);
    let p = v0.position.xyz * b.x + v1.position.xyz * b.y + v2.position.xyz * b.z;
    var n_geom = cross(v1.position.xyz - v0.position.xyz, v2.position.xyz - v0.position.xyz);
    if dot(n_geom, n_geom) > 0.0 {
        n_geom = normalize(n_geom);
    } else {
        n_geom = vec3<f32>(0.0, 0.0, 1.0);
    }
    let n = v0.normal.xyz * b.x + v1.normal.xyz * b.y + v2.normal.xyz * b.z;
    let tg = v0.tangent.xyz * b.x + v1.tangent.xyz * b.y + v2.tangent.xyz * b.z;
    let frame_l = local_frame(n, vec4<f32>(tg, v0.tangent.w), n_geom);
    let uv = v0.uv.xy * b.x + v1.uv.xy * b.y + v2.uv.xy * b.z;
    let texel = texel_of(uv, vec2<f32>(TILE_X, TILE_Y), vec2<u32>(TEXELS_X, TEXELS_Y));

    let cam = frame_u.camera;
    // Selects, not branches, on the uniform's values.
    var to_eye = select(normalize(cam.origin.xyz - p), -cam.forward.xyz, cam.half.z > 0.5);
    to_eye = select(to_eye, cam.shade_view.xyz, cam.shade_view.w > 0.5);
    var wv = to_local(frame_l, to_eye);
    wv.z = max(wv.z, 1e-3);
    let views = view_taps(normalize(wv));
    let t0 = tap_record(views.base, texel);
    // Every tap is evaluated, zero weights too (their terms are exactly
    // zero): llvmpipe would run a per-lane branch's body anyway. The nearest
    // variants' single tap is the first.
    var fcore = vec3<f32>(0.0);
    for (var c = 0u; c < VIEW_TAPS; c++) {
        let corner = views.corners[c];
        fcore += views.weights[c] * core_at(t0, corner, views.samples[corner]);
    }

    var rad = vec3<f32>(0.0);
    if !ENVIRONMENT {
        for (var l = 0u; l < LIGHTS; l++) {
            let light = frame_u.lights[l];
            var r = vec3<f32>(0.0);
            let local = to_local(frame_l, light.direction.xyz);
            if local.z > 0.0 && (!SHADOWS || lit(l, p, n_geom)) {
                var ls = hemisphere_lookup(local, LIGHT_N, true);
                if LIGHT_TAPS == 1u {
                    ls = nearest(ls);
                }
                if LIGHT_TAPS == 3u {
                    ls = linear_lookup(ls);
                }
                for (var c = 0u; c < VIEW_TAPS; c++) {
                    let corner = views.corners[c];
                    r += views.weights[c] * shell_local_at(t0, corner, views.samples[corner], ls);
                }
            }
            let at = l * frame_u.flags.w;
            let lc = shading_at(at + i0) * b.x + shading_at(at + i1) * b.y + shading_at(at + i2) * b.z;
            r += fcore * max(lc, vec3<f32>(0.0));
            rad += r * light.irradiance.xyz;
        }
    } else {
        // Four SH coefficients at a time: their local light vectors (M_T L,
        // interpolated: two texels of f16 halves a block and vertex; zero
        // beyond the coefficients both sides have: the vertex pass wrote
        // zeros from `rows` on, the material's lanes from `SH_COEFFS` on
        // are zero), then each view tap's shell coefficients.
        let stride = frame_u.flags.z;
        let rows = frame.counts.z;
        let row_blocks = (rows + 3u) / 4u;
        for (var blk = 0u; blk < (SH_COEFFS + 3u) / 4u; blk++) {
            var light = mat4x3<f32>();
            if blk < row_blocks {
                light = b.x * light_block(i0, blk, stride) + b.y * light_block(i1, blk, stride)
                    + b.z * light_block(i2, blk, stride);
            }
            for (var c = 0u; c < VIEW_TAPS; c++) {
                let v = views.samples[views.corners[c]];
                let q = 3u * blk;
                let coeffs = terms4(sh_layer(v, q, texel), sh_layer(v, q + 1u, texel), sh_layer(v, q + 2u, texel), 3u);
                rad += views.weights[c] * dot_terms(coeffs, light);
            }
        }
        let lc = shading_blend(3u * ((rows + 7u) / 8u), i0, i1, i2, b, stride).xyz;
        rad += fcore * max(lc, vec3<f32>(0.0));
    }
    textureStore(output, id.xy, vec4<f32>(rad, 1.0));
}
