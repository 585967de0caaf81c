// Per-vertex pass of the SRTF renderer, once per frame: everything that is
// linear in the lighting and varies only per vertex, so that the per-pixel
// pass interpolates it barycentrically (`srtf::render::cpu` interpolates the
// coefficients first and dots after; by linearity it is the same sum).
//
// Local mode: for each light, the core radiance at the light's direction:
// its SH dotted with the light direction's SH values, `S = sum_k c_k
// Y_k(w_l)`; where the object has a direction table (`counts.y` nodes a
// vertex), blended with the table's power mean of the four nodes around
// the light, `T = (sum_t w_t v_t^(1/4))^4`, by how far below the vertex's
// largest node `M` it lies (`srtf::core::table::read`: `a max(S, 0) + (1 -
// a) T`, `a = smoothstep(0.05, 0.25, T / M)`). Without a table `S` is not
// yet clamped: the clamp at zero comes after interpolation, as in the CPU
// renderers.
// Environment mode: the local-frame light vector `M_T L` (one RGB per local
// coefficient, in f16: eight coefficients in three texels of four words),
// then the core term `sum_k c_k L_k` (RGB). The halves cut the shading
// pass's fetches of the light vector from 36 a pixel at 4 bands to 24 (18
// where the compiler merges the texel two blocks share); the CPU twin
// rounds the same values to f16 (`srtf::render::cpu`).
#import shared/render.wgsl

@group(0) @binding(0) var<storage, read> frame: Frame;
// Linear textures (`linear_texel`), read with texel fetches: on llvmpipe
// a fetch whose coordinates differ between lanes is a gather, a
// storage-buffer load a loop over the lanes (the transfer matrices' 256
// loads a vertex were most of the environment frame's vertex pass).
// Per vertex, `counts.x` RGB coefficients of L_c (vec4 `v * counts.x + k`);
// after every vertex's, local mode's table: `counts.y` RGB nodes a vertex
// (vec4 `vertices * counts.x + v * counts.y + j`), the vertex's largest
// node of channel c in the w lane of its node c.
@group(0) @binding(1) var core_sh: texture_2d<f32>;
// Per vertex, a `t x t` matrix (row: local, column: object frame), each row
// in `ceil(t / 4)` texels of four columns (zero-padded): texel
// `(v * t + i) * ceil(t / 4) + j / 4`.
@group(0) @binding(2) var transfer: texture_2d<f32>;
// Local mode: per light `counts.x` SH values (x lane), and with a table
// its four nodes after them (x: index bits, y: weight). Environment: the
// object-frame SH light vector, RGB per coefficient. A uniform buffer: on
// llvmpipe a storage-buffer load is a loop over the lanes even when they all
// read one value (these loads were half the pass), a uniform load of one
// value is a single load. (No count that steers a loop lives here: llvmpipe
// compiles a variant of the shader per value of such a uniform.)
const LIGHTING_ENTRIES: u32 = 272u;
@group(0) @binding(3) var<uniform> lighting: array<vec4<f32>, LIGHTING_ENTRIES>;
// The results, texel `l * vertices + v` (local: light l of vertex v, f32
// bits) or `v * stride + i` (environment) of a linear texture of four words
// a texel (`linear_texel`), which the shading pass reads with texel fetches.
@group(0) @binding(4) var shading: texture_storage_2d<rgba32uint, write>;
// x: transfer side t (coefficients per row).
@group(0) @binding(5) var<storage, read> transfer_dims: vec4<u32>;

@compute @workgroup_size(64, 1, 1)
fn cs_main(@builtin(global_invocation_id) id: vec3<u32>) {
    let v = id.x;
    if v >= frame.flags.w {
        return;
    }
    let nk = frame.counts.x;
    let stride = frame.flags.z;
    let base = v * nk;
    if frame.size.z == 0u && frame.counts.y > 0u {
        let nd = frame.counts.y;
        let table = frame.flags.w * nk + v * nd;
        let top = vec3<f32>(
            textureLoad(core_sh, linear_texel(table), 0).w,
            textureLoad(core_sh, linear_texel(table + 1u), 0).w,
            textureLoad(core_sh, linear_texel(table + 2u), 0).w,
        );
        let per = nk + 4u;
        for (var l = 0u; l < frame.size.w; l++) {
            var sh = vec3<f32>(0.0);
            for (var k = 0u; k < nk; k++) {
                sh += textureLoad(core_sh, linear_texel(base + k), 0).xyz * lighting[l * per + k].x;
            }
            var acc = vec3<f32>(0.0);
            for (var t = 0u; t < 4u; t++) {
                let e = lighting[l * per + nk + t];
                let value = max(textureLoad(core_sh, linear_texel(table + bitcast<u32>(e.x)), 0).xyz, vec3<f32>(0.0));
                acc += e.y * sqrt(sqrt(value));
            }
            let sq = acc * acc;
            let tv = sq * sq;
            let r = select(vec3<f32>(0.0), tv / top, top > vec3<f32>(0.0));
            let a = smoothstep(vec3<f32>(0.05), vec3<f32>(0.25), r);
            let lc = a * max(sh, vec3<f32>(0.0)) + (vec3<f32>(1.0) - a) * tv;
            textureStore(shading, linear_texel(l * frame.flags.w + v), bitcast<vec4<u32>>(vec4<f32>(lc, 0.0)));
        }
        return;
    }
    if frame.size.z == 0u {
        for (var l = 0u; l < frame.size.w; l++) {
            var acc = vec3<f32>(0.0);
            for (var k = 0u; k < nk; k++) {
                acc += textureLoad(core_sh, linear_texel(base + k), 0).xyz * lighting[l * nk + k].x;
            }
            // Light-major: a light's terms of neighbouring vertices are
            // neighbouring texels (the shading pass reads one texel a
            // vertex, where vertex-major at the environment's stride put
            // each in its own cache line).
            textureStore(shading, linear_texel(l * frame.flags.w + v), bitcast<vec4<u32>>(vec4<f32>(acc, 0.0)));
        }
        return;
    }
    var core = vec3<f32>(0.0);
    for (var k = 0u; k < frame.counts.y; k++) {
        core += textureLoad(core_sh, linear_texel(base + k), 0).xyz * lighting[k].xyz;
    }
    let t = transfer_dims.x;
    let rows = frame.counts.z;
    // Eight rows at a time, their 24 RGB values as f16 in three texels
    // (value `3 i + c` in half `(3 i + c) % 2` of word `(3 i + c) / 2`; rows
    // from `rows` on are zero), then the core term.
    let pairs = (rows + 7u) / 8u;
    for (var ip = 0u; ip < pairs; ip++) {
        let i = 8u * ip;
        let a = rows6(light_row(v, i, rows, t), light_row(v, i + 1u, rows, t));
        let b = rows6(light_row(v, i + 2u, rows, t), light_row(v, i + 3u, rows, t));
        let c = rows6(light_row(v, i + 4u, rows, t), light_row(v, i + 5u, rows, t));
        let d = rows6(light_row(v, i + 6u, rows, t), light_row(v, i + 7u, rows, t));
        let at = v * stride + 3u * ip;
        textureStore(shading, linear_texel(at), vec4<u32>(a, b.x));
        textureStore(shading, linear_texel(at + 1u), vec4<u32>(b.yz, c.xy));
        textureStore(shading, linear_texel(at + 2u), vec4<u32>(c.z, d));
    }
    textureStore(shading, linear_texel(v * stride + 3u * pairs), bitcast<vec4<u32>>(vec4<f32>(core, 0.0)));
}

// Two rows' RGB values as three words of f16 pairs.
fn rows6(a: vec3<f32>, b: vec3<f32>) -> vec3<u32> {
    return vec3<u32>(pack2x16float(a.xy), pack2x16float(vec2<f32>(a.z, b.x)), pack2x16float(b.yz));
}

// Row `i` of vertex v's transfer matrix times the lighting (RGB); zero from
// `rows` on.
fn light_row(v: u32, i: u32, rows: u32, t: u32) -> vec3<f32> {
    if i >= rows {
        return vec3<f32>(0.0);
    }
    let cols = frame.counts.w;
    let blocks = (t + 3u) / 4u;
    var acc = vec3<f32>(0.0);
    let row = (v * t + i) * blocks;
    for (var jb = 0u; jb < (cols + 3u) / 4u; jb++) {
        let m = textureLoad(transfer, linear_texel(row + jb), 0);
        // Columns from `cols` on are not used.
        let j = 4u * jb;
        let keep = vec4<f32>(vec4<u32>(j, j + 1u, j + 2u, j + 3u) < vec4<u32>(cols));
        let mk = m * keep;
        acc += mk.x * lighting[j].xyz + mk.y * lighting[j + 1u].xyz + mk.z * lighting[j + 2u].xyz
            + mk.w * lighting[j + 3u].xyz;
    }
    return acc;
}
