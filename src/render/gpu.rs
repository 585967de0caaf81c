//! The resident GPU renderer (wgpu; runs on the device thread of
//! [`crate::gpu::Gpu`], inside its jobs).
//!
//! # Design
//! - **Resident assets.** [`Renderer::upload_material`] puts the compressed
//!   material's packed arrays into a texture of four words a texel: the
//!   shell SH and the weights (where they are not in uniform buffers) as
//!   the bytes of [`Compressed::uploads`], reordered by record; the maps and
//!   the core by 2 x 2 block of the view grid (`tap_records`), so that a
//!   pixel's view taps (three of a block's four corners with the default
//!   lookups, all four with bilinear ones) read adjacent texels, which repeats each view's
//!   codes in up to four blocks ([`GpuMaterial::bytes`] counts what the GPU
//!   holds: 22.5 MB for the jade material's 15.9 MB of codes).
//!   [`Renderer::upload_object`] puts the mesh,
//!   the per-vertex `L_c` coefficients and the transfer matrices into
//!   others. Both stay until their handles drop. A frame uploads only its
//!   parameters (one uniform, the lights' SH values or the environment's SH
//!   vector).
//! - **Passes per frame.** (1) a compute pass per vertex (`vertex.wgsl`)
//!   dots the vertex's coefficients with the frame's lighting; (2) in local
//!   mode with shadows, a depth-only pass per light into a shadow-map array
//!   layer; (3) a visibility pass (`raster.wgsl`, back faces culled: a
//!   pixel shows the first front face along its ray, as the CPU twin's
//!   rays and the reference's camera rays do) writes the triangle per
//!   pixel and clears the frame (the shading pass intersects the pixel's
//!   ray with that triangle for the barycentrics, as the CPU twin does,
//!   rather than read interpolated ones from a second target); (4) a compute pass
//!   (`compact.wgsl`) lists the covered pixels; (5) a compute pass
//!   (`resolve.wgsl`), dispatched indirectly over that list, shades each
//!   covered pixel once (deferred shading) into an `Rgba32Float` storage
//!   texture, which is copied to a staging buffer with 256-byte-aligned rows
//!   and read back.
//! - **Costs on llvmpipe** (`srtf bench render --profile`; BENCHMARKS.md
//!   "Frame time"). The software driver runs a shader in 8-lane SIMD groups
//!   and executes every side of a branch that is not uniform, every case of
//!   a switch on a value read from a buffer, and keeps loops over such
//!   counts rolled. Hence the compaction (an early return on background
//!   pixels saved nothing: every pixel paid for the whole shading), and
//!   shading pipelines per material layout, mode and light count
//!   ([`GpuMaterial`] holds three for one light: local, local with shadows,
//!   environment; the renderer builds others on first use): the layout
//!   (grid, terms, formats, tile), the mode and the light count enter
//!   `resolve.wgsl` as override constants, so that the decode is one case,
//!   the loops unroll (with naga's loop bounding off for that file,
//!   `shaders::module_counted_loops`: its extra exit kept them rolled), and
//!   a local frame does not run the environment's code masked off (it did
//!   while the mode was a frame value: 23 % of a local frame). A storage-buffer load is a loop over the lanes even
//!   where all read one value, so the shading pass's local mode reads none
//!   (the environment's one is its count of transfer rows, which steers a
//!   branch): the frame and the list's length come as uniforms (read only
//!   in arithmetic: llvmpipe compiles a variant of a shader per value of a
//!   uniform that steers control flow), the covered pixels as a texture.
//! - **Linear textures read with texel fetches, never the sampler.**
//!   Every lookup of the SRTF is an explicit blend over the hemisphere
//!   grid's samples ([`Interpolation`]: piecewise linear, three taps, by
//!   default; bilinear, four; the hemisphere map is not a texture's
//!   bilinear filter), so no fetch needs filtering, which costs many times
//!   a load on Mesa's software rasteriser. The arrays a pixel or vertex
//!   indexes by its own texel, triangle or vertex (the material's codes,
//!   the vertices, triangles, `L_c` coefficients, transfer matrices and the
//!   vertex pass's results) are linear textures ([`LINEAR_WIDTH`] texels a
//!   row) read with `textureLoad`, which llvmpipe compiles to a gather;
//!   from storage buffers the same loads were per-lane loops (below; the
//!   change made environment frames about 1.8x and local ones 1.2x cheaper,
//!   BENCHMARKS.md). The shader decodes unorm8 / unorm16 / f16 / f32 codes
//!   itself and applies each map's scale and offset (a unorm array's
//!   `1 / max code` folded into its scales here at upload: llvmpipe turns
//!   `unpack4x8unorm` into divisions). An array longer than the device's
//!   largest texture holds is refused with a message, not truncated.
//! - Targets (visibility, depth, output, staging) are kept per frame size
//!   and reused; the visibility pass clears the output, so the background
//!   costs no per-pixel store.
//! - **Which buffers.** On llvmpipe a storage-buffer load whose index
//!   differs between lanes is a loop over the 8 lanes with a bounds check
//!   and a branch per lane (about 15 instructions a lane, seen in the JIT's
//!   code under `perf`); a uniform-buffer load is a plain gather. So what
//!   fits 64 KiB and is read by every pixel sits in uniform buffers: the
//!   camera and lights, the per-layer scales and offsets, and the local
//!   shell's weights (texel-independent, 96 of a pixel's ~110 code loads at
//!   the defaults; [`GpuMaterial::weights_in_uniforms`]). But a uniform
//!   that steers control flow makes Mesa specialise the shader on its
//!   values and compile a variant per value (a 1.8 s compile per new camera
//!   when the frame's counts were uniforms, measured with `srtf bench
//!   render --orbit-deg 5` and the shader cache off): what steers the loops
//!   and branches is read from the frame's storage-buffer copy.

use std::sync::Mutex;
use std::time::Instant;

use bytemuck::{Pod, Zeroable};
use glam::DVec3;
use wgpu::util::DeviceExt;

pub use super::Interpolation;
pub use crate::hemisphere::Taps;

use super::{Counts, FrameParams, MAX_LIGHTS, Mode, RenderError, invalid};
use crate::compress::{Compressed, Format};
use crate::gpu::GpuContext;
use crate::gpu::readback::{FrameFormat, Readback, ReadbackError, padded_bytes_per_row};
use crate::gpu::shaders;
use crate::image_io::Image;
use crate::object::ObjectAsset;
use crate::sh;

/// Terms times channels the shader's per-pixel arrays hold.
pub const MAX_SCALARS: usize = 96;

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct CameraU {
    origin: [f32; 4],
    right: [f32; 4],
    up: [f32; 4],
    forward: [f32; 4],
    half: [f32; 4],
    depth: [f32; 4],
    shade_view: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct ShadowViewU {
    origin: [f32; 4],
    right: [f32; 4],
    up: [f32; 4],
    forward: [f32; 4],
    half: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct LightU {
    direction: [f32; 4],
    irradiance: [f32; 4],
    shadow: ShadowViewU,
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct FrameU {
    camera: CameraU,
    size: [u32; 4],
    flags: [u32; 4],
    counts: [u32; 4],
    lights: [LightU; MAX_LIGHTS],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct MaterialU {
    grid: [u32; 4],
    terms: [u32; 4],
    formats: [u32; 4],
    code_base: [u32; 4],
    params: [u32; 4],
    scalars: [u32; 4],
    misc: [u32; 4],
    tile: [f32; 4],
}

#[repr(C)]
#[derive(Clone, Copy, Debug, Default, Pod, Zeroable)]
struct VertexU {
    /// xyz: position; w: the surface coordinate u, mm.
    position_u: [f32; 4],
    /// xyz: normal; w: the surface coordinate v, mm.
    normal_v: [f32; 4],
    tangent: [f32; 4],
}

fn format_code(f: Format) -> u32 {
    match f {
        Format::Unorm8 => 0,
        Format::Unorm16 => 1,
        Format::F16 => 2,
        Format::F32 => 3,
    }
}

/// The shading pass's variants, one pipeline each (`resolve.wgsl`'s
/// `ENVIRONMENT` and `SHADOWS` override constants): llvmpipe runs both
/// sides of a branch on a frame value, so the mode and the shadow test are
/// fixed per pipeline rather than read from the frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Shading {
    Local,
    LocalShadows,
    Environment,
}

impl Shading {
    const ALL: [Shading; 3] = [Shading::Local, Shading::LocalShadows, Shading::Environment];

    fn of(local: bool, shadows: bool) -> Shading {
        match (local, shadows) {
            (false, _) => Shading::Environment,
            (true, false) => Shading::Local,
            (true, true) => Shading::LocalShadows,
        }
    }
}

/// A compressed material resident on the GPU.
#[derive(Debug)]
pub struct GpuMaterial {
    bind_group: wgpu::BindGroup,
    /// The shading pipelines specialised for this material's layout, one per
    /// [`Shading`] variant (in the order of [`Shading::ALL`]), for one light
    /// (other light counts: [`Renderer`]'s cache, by `layout`).
    resolve: [wgpu::ComputePipeline; 3],
    layout: MaterialLayout,
    texels: [usize; 2],
    /// Bytes the GPU holds for it: the codes texture (whole rows; the view
    /// taps' records repeat the maps and the core, see `tap_records`), the
    /// per-layer scales and offsets and the weights' uniform buffers.
    pub bytes: u64,
    weights_uniform: bool,
    _buffers: Vec<wgpu::Buffer>,
    _codes: wgpu::Texture,
}

impl GpuMaterial {
    /// Whether the local shell's weights sit in uniform buffers rather than
    /// with the other codes in a storage buffer: they do where there are at
    /// most 4096 (view, light) pairs and a 16-byte entry holds every block
    /// of four terms' codes of one colour slot (k <= 16 in unorm8, 8 in
    /// unorm16 or f16, 4 in f32), as at the defaults.
    pub fn weights_in_uniforms(&self) -> bool {
        self.weights_uniform
    }
}

/// An object resident on the GPU.
#[derive(Debug)]
pub struct GpuObject {
    /// The vertices (three texels each: position and u, normal and v,
    /// tangent; [`VertexU`]) and
    /// the triangles (one texel each: the three vertex indices) as linear
    /// textures ([`LINEAR_WIDTH`]), which the shading pass reads with texel
    /// fetches.
    vertices: wgpu::Texture,
    triangles: wgpu::Texture,
    /// Each triangle's three corner positions in draw order, the vertex
    /// buffer of the (non-indexed) visibility and shadow draws: the
    /// visibility pass's fragments write the triangle's index, which a
    /// non-indexed draw's flat attributes carry. (Indexed draws were tried:
    /// with `@builtin(primitive_index)` lavapipe takes the draw's primitive
    /// assembler, 18 ms of the vertex stage's thread a frame instead of 9;
    /// with vertices copied so that each triangle's first vertex carries
    /// its index, the vertex stage ran about half as long but the indexed
    /// fetch and vertex cache took as much again: no gain, BENCHMARKS.md.)
    corners: wgpu::Buffer,
    /// The core radiance's SH (a vec4 per coefficient) and the transfer
    /// matrices (rows of vec4 blocks), linear textures.
    core_sh: wgpu::Texture,
    transfer: wgpu::Texture,
    transfer_dims: wgpu::Buffer,
    /// The vertex pass's per-vertex terms (`stride` texels a vertex), a
    /// linear texture.
    shading: wgpu::Texture,
    stride: usize,
    vertex_count: usize,
    triangle_count: usize,
    core_bands: usize,
    /// Nodes of the `L_c` table per vertex and its octahedral side (0: none).
    core_nodes: usize,
    core_directions: usize,
    transfer_bands: usize,
    centre: DVec3,
    radius: f64,
    /// Bytes uploaded (mesh, corner positions, coefficients, matrices, the
    /// per-vertex shading terms; linear textures count whole rows).
    pub bytes: u64,
    /// Unique among the objects of a process (the shadow maps' cache key).
    id: u64,
    /// The lighting the `shading` buffer holds the vertex pass's results
    /// for (a digest of everything the pass reads besides the object), or
    /// `None`.
    shading_key: Mutex<Option<blake3::Hash>>,
}

/// Ids of uploaded objects.
static NEXT_OBJECT_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

impl GpuMaterial {
    /// Texels of the material's tile.
    pub fn texels(&self) -> [usize; 2] {
        self.texels
    }
}

impl GpuObject {
    /// Vertex count.
    pub fn vertices(&self) -> usize {
        self.vertex_count
    }
}

/// Wall times of one frame, ms.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct FrameTimes {
    /// Recording and submitting the passes, and the GPU running them.
    pub render_ms: f64,
    /// Mapping the staging buffer and converting it to an image.
    pub readback_ms: f64,
}

/// A frame from the GPU.
#[derive(Clone, Debug)]
pub struct GpuFrame {
    /// Linear radiance (row 0 at the top).
    pub image: Image,
    /// Per pixel, the triangle seen plus one (0: background), when asked for.
    pub triangle: Option<Vec<u32>>,
    /// Wall times.
    pub times: FrameTimes,
}

struct Targets {
    width: u32,
    height: u32,
    triangle: wgpu::Texture,
    depth: wgpu::Texture,
    output: wgpu::Texture,
    /// The covered pixels' count and dispatch (`CoveredList` in
    /// `shared/render.wgsl`), and the pixels, a linear texture.
    covered: wgpu::Buffer,
    covered_pixels: wgpu::Texture,
    /// The list's first four words, copied after the compaction pass: the
    /// shading pass reads its length as a uniform (`covered_count`).
    covered_count: wgpu::Buffer,
    readback: Readback,
    triangle_readback: wgpu::Buffer,
}

struct ShadowMaps {
    side: u32,
    layers: u32,
    texture: wgpu::Texture,
    /// The object and light views the maps hold depth for, or `None`.
    key: Option<(u64, blake3::Hash)>,
}

/// Passes a profiling frame leaves out ([`Renderer::render_skipping`], for
/// `srtf bench render --profile`): the cost of a pass is the difference in
/// process CPU time with and without it. A frame with a pass left out is not
/// a valid image.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Skip {
    /// The per-vertex compute pass.
    pub vertex: bool,
    /// The shadow maps' draws (their clears stay).
    pub shadow_draw: bool,
    /// The shadow-map passes, clears included.
    pub shadow_pass: bool,
    /// The visibility draw (its clears stay).
    pub visibility_draw: bool,
    /// The compaction pass that lists the covered pixels.
    pub compact: bool,
    /// The shading (resolve) dispatch.
    pub resolve: bool,
}

/// What a shading pipeline is specialised for: `resolve.wgsl`'s override
/// constants, in the order of [`LAYOUT_CONSTANTS`].
/// (`TILE_X`, `TILE_Y` as their f32 bits.)
type MaterialLayout = [u32; 28];

/// The names of `resolve.wgsl`'s material-layout override constants.
const LAYOUT_CONSTANTS: [&str; 28] = [
    "TEXELS_X",
    "TEXELS_Y",
    "VIEW_N",
    "LIGHT_N",
    "TERMS",
    "MAP_CHANNELS",
    "WEIGHT_CHANNELS",
    "SH_COEFFS",
    "FMT_MAPS",
    "FMT_WEIGHTS",
    "FMT_SH",
    "FMT_CORE",
    "MAP_SCALARS",
    "WEIGHT_SCALARS",
    "SH_SCALARS",
    "CODE_BASE_TAPS",
    "CODE_BASE_WEIGHTS",
    "CODE_BASE_SH",
    "PARAMS_MAPS",
    "PARAMS_WEIGHTS",
    "PARAMS_SH",
    "PARAMS_CORE",
    "VIEW_BLOCK",
    "PARAMS_UNIFORM",
    "WEIGHTS_UNIFORM",
    "PARAMS_IDENTITY",
    "TILE_X",
    "TILE_Y",
];

/// Entries (vec4) of the material's parameters a uniform buffer holds
/// (`PARAMS_UNIFORM_ENTRIES` in `resolve.wgsl`: 64 KiB, wgpu's default limit).
const PARAMS_UNIFORM_ENTRIES: usize = 4096;

/// Entries (vec4 of u32) of each of the weights' uniform buffers, and how
/// many there are, one per colour slot (`WEIGHT_UNIFORM_ENTRIES` and
/// `weights_u0..2` in `resolve.wgsl`).
const WEIGHT_UNIFORM_ENTRIES: usize = 4096;
const WEIGHT_UNIFORM_BUFFERS: usize = 3;

/// The weights' codes as `resolve.wgsl` reads them from uniform buffers
/// (see `weights_u0` there: buffer `slot` holds layers `p * channels +
/// slot`, block p in an entry's components `p * words` on), or `None` where
/// they do not fit: more than [`WEIGHT_UNIFORM_ENTRIES`] (view, light) pairs
/// or more blocks of four terms than an entry holds.
fn weight_uniforms(w: &crate::compress::quant::Packed, channels: usize) -> Option<Vec<Vec<[u32; 4]>>> {
    let words = w.format.bytes();
    let (views, layers, lights) = (w.shape.units, w.shape.layers_per_unit(), w.shape.len());
    let blocks = layers.div_ceil(channels);
    if views * lights > WEIGHT_UNIFORM_ENTRIES || blocks * words > 4 || channels > WEIGHT_UNIFORM_BUFFERS {
        return None;
    }
    let word = |i: usize| u32::from_le_bytes(w.texels[4 * i..4 * i + 4].try_into().expect("4 bytes"));
    let mut out = vec![vec![[0u32; 4]; WEIGHT_UNIFORM_ENTRIES]; channels];
    for v in 0..views {
        for q in 0..layers {
            let (p, slot) = (q / channels, q % channels);
            for l in 0..lights {
                let texel = (v * layers + q) * lights + l;
                for c in 0..words {
                    out[slot][v * lights + l][p * words + c] = word(texel * words + c);
                }
            }
        }
    }
    Some(out)
}

/// The pipelines, built once per device (the shading pass once per material
/// layout); frames of any size and object.
pub struct Renderer {
    raster: wgpu::RenderPipeline,
    shadow: wgpu::RenderPipeline,
    vertex: wgpu::ComputePipeline,
    compact: wgpu::ComputePipeline,
    compact_layout: wgpu::BindGroupLayout,
    resolve_module: wgpu::ShaderModule,
    resolve_pipeline_layout: wgpu::PipelineLayout,
    interpolation: Interpolation,
    /// Shading pipelines by material layout, variant and light count (the
    /// override constants of `resolve.wgsl`): the one-light ones built when
    /// a material of a new layout is uploaded, others on the first frame
    /// that asks.
    resolve_pipelines: Mutex<Vec<((MaterialLayout, Shading, u32), wgpu::ComputePipeline)>>,
    raster_layout: wgpu::BindGroupLayout,
    shadow_layout: wgpu::BindGroupLayout,
    vertex_layout: wgpu::BindGroupLayout,
    resolve_layout: wgpu::BindGroupLayout,
    material_layout: wgpu::BindGroupLayout,
    targets: Mutex<Option<Targets>>,
    shadow_maps: Mutex<Option<ShadowMaps>>,
    /// Reuse the per-vertex pass and the shadow maps of the previous frame
    /// when only the camera (or the image size, exposure) changed.
    lighting_cache: std::sync::atomic::AtomicBool,
}

impl std::fmt::Debug for Renderer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Renderer").finish_non_exhaustive()
    }
}

fn storage(binding: u32, visibility: wgpu::ShaderStages, read_only: bool) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility,
        ty: wgpu::BindingType::Buffer {
            ty: wgpu::BufferBindingType::Storage { read_only },
            has_dynamic_offset: false,
            min_binding_size: None,
        },
        count: None,
    }
}

fn texture(
    binding: u32,
    sample_type: wgpu::TextureSampleType,
    dim: wgpu::TextureViewDimension,
) -> wgpu::BindGroupLayoutEntry {
    wgpu::BindGroupLayoutEntry {
        binding,
        visibility: wgpu::ShaderStages::COMPUTE,
        ty: wgpu::BindingType::Texture { sample_type, view_dimension: dim, multisampled: false },
        count: None,
    }
}

fn entries<'a>(resources: &[wgpu::BindingResource<'a>]) -> Vec<wgpu::BindGroupEntry<'a>> {
    resources.iter().enumerate().map(|(i, r)| wgpu::BindGroupEntry { binding: i as u32, resource: r.clone() }).collect()
}

/// A storage buffer holding `bytes` (at least 16 bytes: a binding may not be empty).
fn storage_buffer(device: &wgpu::Device, label: &str, bytes: &[u8], extra: wgpu::BufferUsages) -> wgpu::Buffer {
    let mut data = bytes.to_vec();
    data.resize(data.len().max(16).next_multiple_of(4), 0);
    device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
        label: Some(label),
        contents: &data,
        usage: wgpu::BufferUsages::STORAGE | extra,
    })
}

/// Entries of the vertex pass's lighting uniform (`LIGHTING_ENTRIES` in
/// `vertex.wgsl`): [`MAX_LIGHTS`] lights of at most 8 SH bands and the
/// direction table's four nodes.
const LIGHTING_ENTRIES: usize = MAX_LIGHTS * (64 + 4);

const VIS_TRIANGLE: wgpu::TextureFormat = wgpu::TextureFormat::R32Uint;
const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const OUTPUT: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;
/// Formats of the linear textures of an object.
const LINEAR_VEC4: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Float;
const LINEAR_UVEC4: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Uint;
/// The material's codes: four words a texel (`resolve.wgsl`'s `fetch`
/// takes a 16-bit or f32 array's RGBA texel in one fetch, not one per word).
const LINEAR_CODES: wgpu::TextureFormat = wgpu::TextureFormat::Rgba32Uint;
/// Width of a linear texture (`LINEAR_WIDTH` in `shared/render.wgsl`):
/// element i is texel (i % width, i / width).
const LINEAR_WIDTH: usize = 4096;

/// A single-level, single-sample 2D texture of `width x height`.
fn texture_2d<'a>(
    label: &'a str,
    width: u32,
    height: u32,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
) -> wgpu::TextureDescriptor<'a> {
    wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        view_formats: &[],
    }
}

/// Bytes of one texel of `format` (the linear textures' formats are all
/// uncompressed colour formats).
fn texel_bytes(format: wgpu::TextureFormat) -> u64 {
    u64::from(format.block_copy_size(None).unwrap_or(16))
}

/// Bytes a single-level 2D texture holds, padding included.
fn texture_bytes(t: &wgpu::Texture) -> u64 {
    u64::from(t.width()) * u64::from(t.height()) * texel_bytes(t.format())
}

/// What a validation error of the renderer's pipelines tells the user.
fn unsupported(e: &wgpu::Error) -> RenderError {
    let what = match e {
        wgpu::Error::Validation { description, .. } => description.clone(),
        other => other.to_string(),
    };
    let what = what.split_whitespace().collect::<Vec<_>>().join(" ");
    RenderError::Unsupported(format!(
        "the renderer's GPU pipelines failed validation on this adapter ({what}); the renderer is built for \
         Vulkan, Metal or DX12 adapters (Mesa's software Vulkan driver, Debian's mesa-vulkan-drivers, serves \
         where there is no GPU)"
    ))
}

/// A packed array's texels as the shader reads them: record by record,
/// record `unit * len + i` holding the unit's RGBA layers at domain index
/// `i` one after the other (the asset's layout is layer-major, `((unit * L
/// + q) * len + i)`; [`crate::compress::quant`]). So the layers a pixel
/// reads together are adjacent: in unorm8, four layers are one texel of
/// the codes texture, one fetch where the layer-major layout needed four.
/// The same bytes, reordered.
fn records(a: &crate::compress::quant::Packed) -> Vec<u8> {
    let shape = &a.shape;
    let mut out = Vec::with_capacity(a.texels.len());
    for unit in 0..shape.units {
        for i in 0..shape.len() {
            for q in 0..shape.layers_per_unit() {
                out.extend_from_slice(layer_codes(a, unit, q, i));
            }
        }
    }
    out
}

/// The codes of RGBA layer `q` of `unit` at domain index `i` in the asset's
/// layer-major layout (`((unit * L + q) * len + i)`; [`crate::compress::quant`]).
fn layer_codes(a: &crate::compress::quant::Packed, unit: usize, q: usize, i: usize) -> &[u8] {
    let shape = &a.shape;
    let tb = 4 * a.format.bytes();
    let at = ((unit * shape.layers_per_unit() + q) * shape.len() + i) * tb;
    &a.texels[at..at + tb]
}

/// The view taps' records of a material's maps and core, as `resolve.wgsl`
/// reads them (`view_taps`, `tap_record`, `tap_words`): one record per
/// (block of the view grid, texel), blocks major, texels minor. Block
/// `(bi, ai)` of the `max(n - 1, 1)^2` has corners `c = 0..4`, the views
/// `(min(bi + c / 2, n - 1), min(ai + c % 2, n - 1))` in the order of a
/// bilinear lookup's samples; the record holds the four corners' core
/// layers, then the four corners' map layers (each view's group's), then
/// zeros to a whole texel. So a pixel's four view taps read their core and
/// maps from one record, a few adjacent texels (three in unorm8 at k = 8,
/// against eight fetches in as many places of the per-view layout), and
/// neighbouring pixels, which share a block and have adjacent texels, read
/// adjacent records. The price is memory: every view's core and maps are in
/// up to four records, which [`GpuMaterial::bytes`] counts.
fn tap_records(
    maps: &crate::compress::quant::Packed,
    core: &crate::compress::quant::Packed,
    n: usize,
    view_block: usize,
) -> Result<Vec<u8>, RenderError> {
    let nt = core.shape.len();
    if core.shape.units != n * n || core.shape.layers_per_unit() != 1 {
        return Err(invalid("material", "the core's shape does not match the material's grid"));
    }
    let groups = crate::compress::local::view_groups(n, view_block).0;
    if maps.shape.units != groups.iter().max().map_or(0, |g| g + 1) || maps.shape.len() != nt {
        return Err(invalid("material", "the maps' shape does not match the material's grid and view block"));
    }
    let (cb, mb) = (4 * core.format.bytes(), 4 * maps.format.bytes());
    let ml = maps.shape.layers_per_unit();
    let record = (4 * cb + 4 * ml * mb).next_multiple_of(16);
    let nb = n.saturating_sub(1).max(1);
    let mut out = Vec::with_capacity(nb * nb * nt * record);
    for bi in 0..nb {
        for ai in 0..nb {
            let views: [usize; 4] = std::array::from_fn(|c| (bi + c / 2).min(n - 1) * n + (ai + c % 2).min(n - 1));
            for t in 0..nt {
                let start = out.len();
                for &v in &views {
                    out.extend_from_slice(layer_codes(core, v, 0, t));
                }
                for &v in &views {
                    for q in 0..ml {
                        out.extend_from_slice(layer_codes(maps, groups[v], q, t));
                    }
                }
                out.resize(start + record, 0);
            }
        }
    }
    Ok(out)
}

/// Rows of a linear texture of `n` elements on a device whose 2D textures
/// have at most `max_side` texels a side; `Err` with the most elements such
/// a texture holds when `n` is more.
fn linear_rows(n: usize, max_side: usize) -> Result<usize, usize> {
    let most = if LINEAR_WIDTH <= max_side { LINEAR_WIDTH * max_side } else { 0 };
    if n > most {
        return Err(most);
    }
    Ok(n.div_ceil(LINEAR_WIDTH).max(1))
}

/// A 2D texture holding `n` elements (texels of `format`) as a linear
/// array (rows of [`LINEAR_WIDTH`], the last one padded with zeros), filled
/// from `data` when given. Refused, naming `field` and `what`, when the rows
/// would exceed the device's largest 2D texture.
#[allow(clippy::too_many_arguments)]
fn linear_texture(
    ctx: &GpuContext,
    label: &str,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
    n: usize,
    data: Option<&[u8]>,
    field: &str,
    what: &str,
) -> Result<wgpu::Texture, RenderError> {
    let rows = linear_rows(n, ctx.device.limits().max_texture_dimension_2d as usize).map_err(|most| {
        invalid(field, format!("{what} need {n} texels, more than the {most} that this device's largest texture holds"))
    })?;
    let desc = texture_2d(label, LINEAR_WIDTH as u32, rows as u32, format, usage);
    Ok(match data {
        Some(bytes) => {
            let mut padded = bytes.to_vec();
            padded.resize(rows * LINEAR_WIDTH * texel_bytes(format) as usize, 0);
            ctx.device.create_texture_with_data(&ctx.queue, &desc, wgpu::util::TextureDataOrder::LayerMajor, &padded)
        }
        None => ctx.device.create_texture(&desc),
    })
}

impl Renderer {
    /// Compiles the shaders and builds the pipelines (the default lookups,
    /// [`Interpolation::default`]: piecewise linear).
    pub fn new(device: &wgpu::Device) -> Result<Renderer, RenderError> {
        Renderer::with_interpolation(device, Interpolation::default())
    }

    /// [`Renderer::new`] with the given lookup variant. An adapter that
    /// cannot build the pipelines (e.g. an OpenGL one, which cannot render
    /// to the visibility pass's float targets) is an
    /// [`RenderError::Unsupported`] naming what failed, not a panic.
    pub fn with_interpolation(device: &wgpu::Device, interpolation: Interpolation) -> Result<Renderer, RenderError> {
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let built = Renderer::build(device, interpolation);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(unsupported(&e));
        }
        built
    }

    fn build(device: &wgpu::Device, interpolation: Interpolation) -> Result<Renderer, RenderError> {
        use wgpu::ShaderStages as S;
        let layout = |label: &str, e: &[wgpu::BindGroupLayoutEntry]| {
            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor { label: Some(label), entries: e })
        };
        let uniform = |binding: u32, visibility: wgpu::ShaderStages| wgpu::BindGroupLayoutEntry {
            binding,
            visibility,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        };
        let raster_layout = layout("srtf raster", &[uniform(0, S::VERTEX)]);
        let shadow_layout = layout("srtf shadow pass", &[uniform(0, S::VERTEX)]);
        let vertex_layout = layout(
            "srtf vertex pass",
            &[
                storage(0, S::COMPUTE, true),
                texture(1, wgpu::TextureSampleType::Float { filterable: false }, wgpu::TextureViewDimension::D2),
                texture(2, wgpu::TextureSampleType::Float { filterable: false }, wgpu::TextureViewDimension::D2),
                uniform(3, S::COMPUTE),
                wgpu::BindGroupLayoutEntry {
                    binding: 4,
                    visibility: S::COMPUTE,
                    ty: wgpu::BindingType::StorageTexture {
                        access: wgpu::StorageTextureAccess::WriteOnly,
                        format: LINEAR_CODES,
                        view_dimension: wgpu::TextureViewDimension::D2,
                    },
                    count: None,
                },
                storage(5, S::COMPUTE, true),
            ],
        );
        let resolve_layout = layout(
            "srtf resolve",
            &[
                storage(0, S::COMPUTE, true),
                texture(1, wgpu::TextureSampleType::Float { filterable: false }, wgpu::TextureViewDimension::D2),
                texture(2, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                texture(3, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                texture(4, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                texture(5, wgpu::TextureSampleType::Depth, wgpu::TextureViewDimension::D2Array),
                wgpu::BindGroupLayoutEntry {
                    binding: 6,
                    visibility: S::COMPUTE,
                    ty: wgpu::BindingType::StorageTexture {
                        access: wgpu::StorageTextureAccess::WriteOnly,
                        format: wgpu::TextureFormat::Rgba32Float,
                        view_dimension: wgpu::TextureViewDimension::D2,
                    },
                    count: None,
                },
                texture(7, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                uniform(8, S::COMPUTE),
                uniform(9, S::COMPUTE),
            ],
        );
        let compact_layout = layout(
            "srtf compaction",
            &[
                storage(0, S::COMPUTE, true),
                texture(1, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                storage(2, S::COMPUTE, false),
                wgpu::BindGroupLayoutEntry {
                    binding: 3,
                    visibility: S::COMPUTE,
                    ty: wgpu::BindingType::StorageTexture {
                        access: wgpu::StorageTextureAccess::WriteOnly,
                        format: wgpu::TextureFormat::R32Uint,
                        view_dimension: wgpu::TextureViewDimension::D2,
                    },
                    count: None,
                },
            ],
        );
        let material_layout = layout(
            "srtf material",
            &[
                storage(0, S::COMPUTE, true),
                texture(1, wgpu::TextureSampleType::Uint, wgpu::TextureViewDimension::D2),
                uniform(2, S::COMPUTE),
                storage(3, S::COMPUTE, true),
                uniform(4, S::COMPUTE),
                uniform(5, S::COMPUTE),
                uniform(6, S::COMPUTE),
            ],
        );
        let pipeline_layout = |label: &str, groups: &[&wgpu::BindGroupLayout]| {
            let groups: Vec<Option<&wgpu::BindGroupLayout>> = groups.iter().map(|g| Some(*g)).collect();
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: Some(label),
                bind_group_layouts: &groups,
                immediate_size: 0,
            })
        };
        let raster_module = shaders::module(device, "render/raster.wgsl")?;
        let depth_state = |format| wgpu::DepthStencilState {
            format,
            depth_write_enabled: Some(true),
            depth_compare: Some(wgpu::CompareFunction::Less),
            stencil: wgpu::StencilState::default(),
            bias: wgpu::DepthBiasState::default(),
        };
        // The corner positions (`GpuObject::corners`).
        let corners = [Some(wgpu::VertexBufferLayout {
            array_stride: 16,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &[wgpu::VertexAttribute {
                format: wgpu::VertexFormat::Float32x4,
                offset: 0,
                shader_location: 0,
            }],
        })];
        let raster = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("srtf visibility"),
            layout: Some(&pipeline_layout("srtf visibility", &[&raster_layout])),
            vertex: wgpu::VertexState {
                module: &raster_module,
                entry_point: Some("vs_main"),
                compilation_options: Default::default(),
                buffers: &corners,
            },
            // Back faces culled: a pixel shows the first front face along
            // its ray, as the CPU twin's rays do (`Bvh::intersect_front`).
            primitive: wgpu::PrimitiveState { cull_mode: Some(wgpu::Face::Back), ..Default::default() },
            depth_stencil: Some(depth_state(DEPTH)),
            multisample: wgpu::MultisampleState::default(),
            fragment: Some(wgpu::FragmentState {
                module: &raster_module,
                entry_point: Some("fs_main"),
                compilation_options: Default::default(),
                targets: &[
                    Some(wgpu::ColorTargetState {
                        format: VIS_TRIANGLE,
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    }),
                    // The frame: cleared by the pass (the background's
                    // zeros, a tiled clear on the rasteriser's threads), not
                    // written by the fragment shader.
                    Some(wgpu::ColorTargetState {
                        format: OUTPUT,
                        blend: None,
                        write_mask: wgpu::ColorWrites::empty(),
                    }),
                ],
            }),
            multiview_mask: None,
            cache: None,
        });
        let shadow = device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
            label: Some("srtf shadow map"),
            layout: Some(&pipeline_layout("srtf shadow map", &[&raster_layout, &shadow_layout])),
            vertex: wgpu::VertexState {
                module: &raster_module,
                entry_point: Some("vs_shadow"),
                compilation_options: Default::default(),
                buffers: &corners,
            },
            primitive: wgpu::PrimitiveState::default(),
            depth_stencil: Some(depth_state(DEPTH)),
            multisample: wgpu::MultisampleState::default(),
            fragment: None,
            multiview_mask: None,
            cache: None,
        });
        let compute = |file: &str,
                       label: &str,
                       groups: &[&wgpu::BindGroupLayout],
                       constants: &[(&str, f64)]|
         -> Result<_, RenderError> {
            let module = shaders::module(device, file)?;
            Ok(device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(label),
                layout: Some(&pipeline_layout(label, groups)),
                module: &module,
                entry_point: Some("cs_main"),
                compilation_options: wgpu::PipelineCompilationOptions { constants, ..Default::default() },
                cache: None,
            }))
        };
        let vertex = compute("render/vertex.wgsl", "srtf vertex pass", &[&vertex_layout], &[])?;
        let compact = compute("render/compact.wgsl", "srtf compaction", &[&compact_layout], &[])?;
        let resolve_module = shaders::module_counted_loops(device, "render/resolve.wgsl")?;
        let resolve_pipeline_layout = pipeline_layout("srtf resolve", &[&resolve_layout, &material_layout]);
        Ok(Renderer {
            raster,
            shadow,
            vertex,
            compact,
            compact_layout,
            resolve_module,
            resolve_pipeline_layout,
            interpolation,
            resolve_pipelines: Mutex::new(Vec::new()),
            raster_layout,
            shadow_layout,
            vertex_layout,
            resolve_layout,
            material_layout,
            targets: Mutex::new(None),
            shadow_maps: Mutex::new(None),
            lighting_cache: std::sync::atomic::AtomicBool::new(true),
        })
    }

    /// The shading pipeline for materials of `layout` and frames of
    /// `lights` lights (built on first use; a compile on llvmpipe takes
    /// about a second).
    fn resolve_pipeline(
        &self,
        device: &wgpu::Device,
        layout: MaterialLayout,
        shading: Shading,
        lights: u32,
    ) -> Result<wgpu::ComputePipeline, RenderError> {
        let mut cache = self.resolve_pipelines.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, p)) = cache.iter().find(|(k, _)| *k == (layout, shading, lights)) {
            return Ok(p.clone());
        }
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let taps = |t: Taps| f64::from(t.count());
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        let mut constants: Vec<(&str, f64)> = vec![
            ("VIEW_TAPS", taps(self.interpolation.views)),
            ("LIGHT_TAPS", taps(self.interpolation.lights)),
            ("ENVIRONMENT", flag(shading == Shading::Environment)),
            ("SHADOWS", flag(shading == Shading::LocalShadows)),
            ("LIGHTS", f64::from(lights)),
        ];
        constants.extend(LAYOUT_CONSTANTS.iter().zip(layout).map(|(&n, v)| {
            let tile = n.starts_with("TILE_");
            (n, if tile { f64::from(f32::from_bits(v)) } else { f64::from(v) })
        }));
        let pipeline = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("srtf resolve"),
            layout: Some(&self.resolve_pipeline_layout),
            module: &self.resolve_module,
            entry_point: Some("cs_main"),
            compilation_options: wgpu::PipelineCompilationOptions { constants: &constants, ..Default::default() },
            cache: None,
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(unsupported(&e));
        }
        cache.push(((layout, shading, lights), pipeline.clone()));
        Ok(pipeline)
    }

    /// Uploads a compressed material; it stays resident while the handle lives.
    pub fn upload_material(&self, ctx: &GpuContext, m: &Compressed) -> Result<GpuMaterial, RenderError> {
        let device = &ctx.device;
        let (mc, wc) = crate::compress::local::channel_counts(m.channels);
        if m.k * mc.max(wc) > MAX_SCALARS {
            return Err(invalid(
                "material.k",
                format!("{} terms x {} channels exceed the renderer's {MAX_SCALARS}", m.k, mc.max(wc)),
            ));
        }
        if m.maps.shape.len() != m.texel_count() || m.weights.shape.len() != m.light_n * m.light_n {
            return Err(invalid("material", "array shapes do not match the material's grid"));
        }
        // Per RGBA layer of each array: its four maps' scales, then their
        // offsets (the asset's (scale, offset) pairs, arranged so that one
        // load serves a layer; a unorm array's scales divided by its largest
        // code, which `resolve.wgsl` reads as an integer).
        let arrays = [&m.maps, &m.weights, &m.sh, &m.core];
        let mut layer_params: Vec<[f32; 4]> = Vec::new();
        let mut param_base = [0u32; 4];
        for (i, a) in arrays.iter().enumerate() {
            param_base[i] = layer_params.len() as u32;
            let (sc, lpu) = (a.shape.scalars, a.shape.layers_per_unit());
            let per_code = 1.0 / a.format.unorm_max().unwrap_or(1.0);
            for unit in 0..a.shape.units {
                for q in 0..lpu {
                    let lane = |v: &[f32], l: usize| {
                        let s = q * 4 + l;
                        if s < sc { v[unit * sc + s] } else { 0.0 }
                    };
                    layer_params.push(std::array::from_fn(|l| lane(&a.scale, l) * per_code));
                    layer_params.push(std::array::from_fn(|l| lane(&a.offset, l)));
                }
            }
        }
        // The codes in one texture, each array starting on a whole texel of
        // four words (so that an RGBA texel of a 16-bit or f32 array never
        // straddles two): the view taps' records (maps and core), the
        // weights where they do not fit uniform buffers, the shell SH.
        // Arrays whose every value is its code (f16 or f32 with scale 1 and
        // offset 0, `quant`): the shader skips their parameters, which are
        // per view and so a gather of eight lanes a word on llvmpipe.
        let identity = arrays.iter().enumerate().fold(0u32, |bits, (i, a)| bits | (u32::from(a.is_plain()) << i));
        let weight_ubos = weight_uniforms(&m.weights, wc);
        let taps = tap_records(&m.maps, &m.core, m.view_n, m.view_block)?;
        let mut codes: Vec<u8> = Vec::new();
        let mut code_base = [0u32; 4];
        for (i, part) in [Some(taps), weight_ubos.is_none().then(|| records(&m.weights)), Some(records(&m.sh))]
            .into_iter()
            .enumerate()
        {
            code_base[i] = (codes.len() / 4) as u32;
            if let Some(bytes) = part {
                codes.extend_from_slice(&bytes);
                codes.resize(codes.len().next_multiple_of(16), 0);
            }
        }
        let uniform = MaterialU {
            grid: [m.texels[0] as u32, m.texels[1] as u32, m.view_n as u32, m.light_n as u32],
            terms: [m.k as u32, mc as u32, wc as u32, (m.bands * m.bands) as u32],
            formats: arrays.map(|a| format_code(a.format)),
            code_base,
            params: param_base,
            scalars: arrays.map(|a| a.shape.scalars as u32),
            misc: [0, 0, 0, 0],
            tile: [m.tile_mm[0] as f32, m.tile_mm[1] as f32, 0.0, 0.0],
        };
        let layout: MaterialLayout = [
            uniform.grid[0],
            uniform.grid[1],
            uniform.grid[2],
            uniform.grid[3],
            uniform.terms[0],
            uniform.terms[1],
            uniform.terms[2],
            uniform.terms[3],
            uniform.formats[0],
            uniform.formats[1],
            uniform.formats[2],
            uniform.formats[3],
            uniform.scalars[0],
            uniform.scalars[1],
            uniform.scalars[2],
            code_base[0],
            code_base[1],
            code_base[2],
            param_base[0],
            param_base[1],
            param_base[2],
            param_base[3],
            m.view_block.clamp(1, m.view_n.max(1)) as u32,
            u32::from(layer_params.len() <= PARAMS_UNIFORM_ENTRIES),
            u32::from(weight_ubos.is_some()),
            identity,
            uniform.tile[0].to_bits(),
            uniform.tile[1].to_bits(),
        ];
        let [local, shadows, environment] = Shading::ALL;
        let resolve = [
            self.resolve_pipeline(device, layout, local, 1)?,
            self.resolve_pipeline(device, layout, shadows, 1)?,
            self.resolve_pipeline(device, layout, environment, 1)?,
        ];
        let ubuf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("srtf material"),
            contents: bytemuck::bytes_of(&uniform),
            usage: wgpu::BufferUsages::STORAGE,
        });
        let none = wgpu::BufferUsages::empty();

        // The codes as a linear texture of four words a texel: on llvmpipe
        // a texel fetch whose coordinates differ between lanes is a gather,
        // a storage-buffer load a loop over the lanes with a bounds check
        // each.
        let codes_tex = linear_texture(
            ctx,
            "material codes",
            LINEAR_CODES,
            wgpu::TextureUsages::TEXTURE_BINDING,
            codes.len() / 16,
            Some(&codes),
            "material",
            "the packed codes",
        )?;
        let codes_view = codes_tex.create_view(&Default::default());
        // The parameters in a uniform buffer of the fixed size the shader
        // declares when they fit, else in a storage buffer; the other binding
        // gets a placeholder.
        let in_uniform = layer_params.len() <= PARAMS_UNIFORM_ENTRIES;
        let params_buf = if in_uniform {
            let mut padded = layer_params.clone();
            padded.resize(PARAMS_UNIFORM_ENTRIES, [0.0; 4]);
            device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("material layer params"),
                contents: bytemuck::cast_slice(&padded),
                usage: wgpu::BufferUsages::UNIFORM,
            })
        } else {
            storage_buffer(device, "material layer params", bytemuck::cast_slice(&layer_params), none)
        };
        let placeholder = if in_uniform {
            storage_buffer(device, "material params placeholder", &[], none)
        } else {
            device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("material params placeholder"),
                size: (PARAMS_UNIFORM_ENTRIES * 16) as u64,
                usage: wgpu::BufferUsages::UNIFORM,
                mapped_at_creation: false,
            })
        };
        let (uniform_params, storage_params) =
            if in_uniform { (&params_buf, &placeholder) } else { (&placeholder, &params_buf) };
        let mut weight_bufs: Vec<wgpu::Buffer> = weight_ubos
            .iter()
            .flatten()
            .map(|b| {
                device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                    label: Some("material weights"),
                    contents: bytemuck::cast_slice(b),
                    usage: wgpu::BufferUsages::UNIFORM,
                })
            })
            .collect();
        if weight_bufs.len() < WEIGHT_UNIFORM_BUFFERS {
            // One placeholder serves every unused binding.
            weight_bufs.push(device.create_buffer(&wgpu::BufferDescriptor {
                label: Some("material weights placeholder"),
                size: (WEIGHT_UNIFORM_ENTRIES * 16) as u64,
                usage: wgpu::BufferUsages::UNIFORM,
                mapped_at_creation: false,
            }));
        }
        let mut resources = vec![
            ubuf.as_entire_binding(),
            wgpu::BindingResource::TextureView(&codes_view),
            uniform_params.as_entire_binding(),
            storage_params.as_entire_binding(),
        ];
        let last = weight_bufs.len() - 1;
        resources.extend((0..WEIGHT_UNIFORM_BUFFERS).map(|b| weight_bufs[b.min(last)].as_entire_binding()));
        let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("srtf material"),
            layout: &self.material_layout,
            entries: &entries(&resources),
        });
        // What the GPU holds: the packed codes, the per-layer scales and
        // offsets (the asset's 8 bytes per map, padded to whole layers: the
        // core's 3 maps take a 4-lane layer; a uniform buffer is padded to
        // its fixed 64 KiB, and the placeholder counts too). A view's group
        // is computed from the view block (`VIEW_BLOCK`). The weights in
        // uniform buffers take whole 64 KiB buffers, and their placeholder
        // counts too.
        // The codes' texture counts whole rows.
        let codes_bytes = texture_bytes(&codes_tex);
        let weight_bytes: u64 = weight_bufs.iter().map(wgpu::Buffer::size).sum();
        let bytes = codes_bytes + weight_bytes + params_buf.size() + placeholder.size();
        let mut buffers = vec![ubuf, params_buf, placeholder];
        buffers.extend(weight_bufs);
        let weights_uniform = weight_ubos.is_some();
        Ok(GpuMaterial {
            bind_group,
            resolve,
            layout,
            texels: m.texels,
            bytes,
            weights_uniform,
            _buffers: buffers,
            _codes: codes_tex,
        })
    }

    /// Uploads an object; it stays resident while the handle lives.
    pub fn upload_object(&self, ctx: &GpuContext, o: &ObjectAsset) -> Result<GpuObject, RenderError> {
        let device = &ctx.device;
        let mesh = &o.mesh;
        let nv = mesh.positions.len();
        let (cb, tb) = (o.core_bands(), o.transfer_bands());
        if cb > 8 || tb > 8 {
            return Err(invalid(
                "object",
                format!("the renderer takes at most 8 SH bands, the object has {cb} and {tb}"),
            ));
        }
        let nd = o.core_nodes();
        if o.core_radiance.len() != nv * cb * cb * 3
            || o.transfer.len() != nv * (tb * tb).pow(2)
            || o.core_table.len() != nv * nd * 3
        {
            return Err(invalid("object", "per-vertex arrays do not match the vertex count"));
        }
        let vertices: Vec<VertexU> = (0..nv)
            .map(|i| {
                let (p, n, t, uv) = (mesh.positions[i], mesh.normals[i], mesh.tangents[i], mesh.uv_mm[i]);
                VertexU { position_u: [p.x, p.y, p.z, uv.x], normal_v: [n.x, n.y, n.z, uv.y], tangent: t.to_array() }
            })
            .collect();
        // The SH of every vertex, then the table of every vertex, whose first
        // three texels carry the vertex's largest node per channel in their
        // w lanes (`vertex.wgsl`).
        let mut core: Vec<[f32; 4]> = o
            .core_radiance
            .chunks_exact(3)
            .chain(o.core_table.chunks_exact(3))
            .map(|c| [c[0], c[1], c[2], 0.0])
            .collect();
        for v in 0..if nd > 0 { nv } else { 0 } {
            let nodes = &o.core_table[v * nd * 3..(v + 1) * nd * 3];
            for c in 0..3 {
                core[nv * cb * cb + v * nd + c][3] = nodes.iter().skip(c).step_by(3).fold(0.0f32, |a, &b| a.max(b));
            }
        }
        use wgpu::TextureUsages as U;
        let vb = linear_texture(
            ctx,
            "srtf vertices",
            LINEAR_VEC4,
            U::TEXTURE_BINDING,
            nv * 3,
            Some(bytemuck::cast_slice(&vertices)),
            "object",
            "the vertices",
        )?;
        let tris: Vec<[u32; 4]> = mesh.triangles.iter().map(|t| [t[0], t[1], t[2], 0]).collect();
        let ib = linear_texture(
            ctx,
            "srtf triangles",
            LINEAR_UVEC4,
            U::TEXTURE_BINDING,
            tris.len(),
            Some(bytemuck::cast_slice(&tris)),
            "object",
            "the triangles",
        )?;
        // The draws' vertex buffer: read by the fixed-function vertex fetch,
        // which on llvmpipe copies a linear stream, where a fetch through
        // the triangles' indices from a storage buffer is two per-lane loops
        // in the vertex stage, which runs on one thread.
        let corner_positions: Vec<[f32; 4]> = mesh
            .triangles
            .iter()
            .flatten()
            .map(|&i| {
                let p = mesh.positions[i as usize];
                [p.x, p.y, p.z, 1.0]
            })
            .collect();
        let corners = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("srtf corners"),
            contents: bytemuck::cast_slice(&corner_positions),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let cb_buf = linear_texture(
            ctx,
            "srtf core sh",
            LINEAR_VEC4,
            U::TEXTURE_BINDING,
            core.len(),
            Some(bytemuck::cast_slice(&core)),
            "object",
            "the core radiance coefficients",
        )?;
        // Each matrix row in blocks of four columns, zero-padded.
        let t = tb * tb;
        let blocks = t.div_ceil(4);
        let mut rows = vec![[0f32; 4]; nv * t * blocks];
        for (r, row) in o.transfer.chunks_exact(t).enumerate() {
            for (j, &x) in row.iter().enumerate() {
                rows[r * blocks + j / 4][j % 4] = x;
            }
        }
        let tr = linear_texture(
            ctx,
            "srtf transfer",
            LINEAR_VEC4,
            U::TEXTURE_BINDING,
            rows.len(),
            Some(bytemuck::cast_slice(&rows)),
            "object",
            "the transfer matrices",
        )?;
        let dims = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("srtf transfer dims"),
            contents: bytemuck::bytes_of(&[(tb * tb) as u32, 0, 0, 0]),
            usage: wgpu::BufferUsages::STORAGE,
        });
        // Four words a texel. Local mode: one texel per light and vertex
        // (f32 bits), light-major (texel `l * vertices + v`). Environment,
        // per vertex: the local light vector's coefficients as f16, RGB,
        // eight coefficients (24 halves) in three texels, then the core term
        // (f32 bits). f16 halves the shading pass's fetches of the light
        // vector (see `vertex.wgsl`).
        let stride = MAX_LIGHTS.max(3 * (tb * tb).div_ceil(8) + 1);
        let shading = linear_texture(
            ctx,
            "srtf per-vertex shading",
            LINEAR_CODES,
            U::STORAGE_BINDING | U::TEXTURE_BINDING,
            nv * stride,
            None,
            "object",
            "the per-vertex shading terms",
        )?;
        let (centre, radius) = super::bounds(mesh);
        let bytes = [
            texture_bytes(&vb),
            texture_bytes(&ib),
            corners.size(),
            texture_bytes(&cb_buf),
            texture_bytes(&tr),
            texture_bytes(&shading),
        ]
        .iter()
        .sum();
        Ok(GpuObject {
            vertices: vb,
            triangles: ib,
            corners,
            core_sh: cb_buf,
            transfer: tr,
            transfer_dims: dims,
            shading,
            stride,
            vertex_count: nv,
            triangle_count: mesh.triangles.len(),
            core_bands: cb,
            core_nodes: nd,
            core_directions: o.header.settings.core.directions,
            transfer_bands: tb,
            centre,
            radius,
            bytes,
            id: NEXT_OBJECT_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            shading_key: Mutex::new(None),
        })
    }

    fn targets(
        &self,
        ctx: &GpuContext,
        width: u32,
        height: u32,
    ) -> Result<std::sync::MutexGuard<'_, Option<Targets>>, RenderError> {
        let device = &ctx.device;
        let mut guard = self.targets.lock().unwrap_or_else(|e| e.into_inner());
        if guard.as_ref().is_some_and(|t| t.width == width && t.height == height) {
            return Ok(guard);
        }
        let tex = |label: &str, format, usage| device.create_texture(&texture_2d(label, width, height, format, usage));
        use wgpu::TextureUsages as U;
        let triangle =
            tex("srtf visibility triangle", VIS_TRIANGLE, U::RENDER_ATTACHMENT | U::TEXTURE_BINDING | U::COPY_SRC);
        let depth = tex("srtf depth", DEPTH, U::RENDER_ATTACHMENT);
        // A render attachment too: the visibility pass clears it.
        let output = tex("srtf frame", OUTPUT, U::STORAGE_BINDING | U::COPY_SRC | U::RENDER_ATTACHMENT);
        let readback = Readback::new(device, width, height, FrameFormat::Rgba32Float)?;
        let triangle_readback = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("srtf triangle readback"),
            size: u64::from(padded_bytes_per_row(width, 4)) * u64::from(height),
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        let covered = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("srtf covered pixels"),
            size: 16,
            usage: wgpu::BufferUsages::STORAGE
                | wgpu::BufferUsages::INDIRECT
                | wgpu::BufferUsages::COPY_DST
                | wgpu::BufferUsages::COPY_SRC,
            mapped_at_creation: false,
        });
        let covered_count = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("srtf covered count"),
            size: 16,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        // One texel a pixel; a frame too large for the device's largest
        // texture is refused with a message.
        let covered_pixels = linear_texture(
            ctx,
            "srtf covered pixels",
            wgpu::TextureFormat::R32Uint,
            U::STORAGE_BINDING | U::TEXTURE_BINDING,
            width as usize * height as usize,
            None,
            "width",
            &format!("the covered pixels of a {width} x {height} frame"),
        )?;
        *guard = Some(Targets {
            width,
            height,
            triangle,
            depth,
            output,
            covered,
            covered_pixels,
            covered_count,
            readback,
            triangle_readback,
        });
        Ok(guard)
    }

    fn shadow_maps(
        &self,
        device: &wgpu::Device,
        side: u32,
        layers: u32,
    ) -> std::sync::MutexGuard<'_, Option<ShadowMaps>> {
        let mut guard = self.shadow_maps.lock().unwrap_or_else(|e| e.into_inner());
        if guard.as_ref().is_some_and(|s| s.side == side && s.layers == layers) {
            return guard;
        }
        let texture = device.create_texture(&wgpu::TextureDescriptor {
            label: Some("srtf shadow maps"),
            size: wgpu::Extent3d { width: side, height: side, depth_or_array_layers: layers },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: DEPTH,
            usage: wgpu::TextureUsages::RENDER_ATTACHMENT | wgpu::TextureUsages::TEXTURE_BINDING,
            view_formats: &[],
        });
        *guard = Some(ShadowMaps { side, layers, texture, key: None });
        guard
    }

    /// Whether frames reuse the lighting-only passes (the per-vertex pass
    /// and the shadow maps) of the previous frame of the same object and
    /// lighting. On by default; `srtf bench render` measures both ways.
    pub fn set_lighting_cache(&self, on: bool) {
        self.lighting_cache.store(on, std::sync::atomic::Ordering::Relaxed);
        if !on {
            *self.shadow_maps.lock().unwrap_or_else(|e| e.into_inner()) = None;
        }
    }

    /// Renders one frame of `object` made of `material`. With `triangles`
    /// the visibility buffer's triangle ids come back too (for tests).
    pub fn render(
        &self,
        ctx: &GpuContext,
        material: &GpuMaterial,
        object: &GpuObject,
        params: &FrameParams,
        triangles: bool,
    ) -> Result<GpuFrame, RenderError> {
        self.render_skipping(ctx, material, object, params, triangles, Skip::default())
    }

    /// [`Renderer::render`] leaving out the passes `skip` names (profiling).
    pub fn render_skipping(
        &self,
        ctx: &GpuContext,
        material: &GpuMaterial,
        object: &GpuObject,
        params: &FrameParams,
        triangles: bool,
        skip: Skip,
    ) -> Result<GpuFrame, RenderError> {
        let started = Instant::now();
        let device = &ctx.device;
        let (centre, radius) = (object.centre, object.radius);
        let rays = params.check_with_bounds(centre, radius)?;
        let (w, h) = (params.width, params.height);
        let counts = Counts::new(object.core_bands, object.transfer_bands, params.environment.as_ref());
        let [right, up, forward] = rays.basis();
        let origin = rays.origin();
        let half = rays.half_extent();
        let v4 = |v: DVec3, w: f32| [v.x as f32, v.y as f32, v.z as f32, w];
        // Depth range along forward covering the bounding sphere.
        let dist = (centre - origin).dot(forward);
        let (near, far) = if rays.is_orthographic() {
            ((dist - radius * 1.01).max(0.0) - 1.0, dist + radius * 1.01 + 1.0)
        } else {
            ((dist - radius * 1.01).max(radius * 1e-4).max(1e-4), (dist + radius * 1.01).max(radius * 1e-3))
        };
        let camera = CameraU {
            origin: v4(origin, 1.0),
            right: v4(right, 0.0),
            up: v4(up, 0.0),
            forward: v4(forward, 0.0),
            half: [half[0] as f32, half[1] as f32, if rays.is_orthographic() { 1.0 } else { 0.0 }, 0.0],
            depth: [near as f32, far as f32, 0.0, 0.0],
            shade_view: match params.shade_view {
                Some(d) => v4(d.normalize(), 1.0),
                None => [0.0; 4],
            },
        };
        let local = params.mode == Mode::Local;
        let shadows = local && params.shadows;
        let side = if shadows { params.shadow_map } else { 1 };
        let mut lights = [LightU::default(); MAX_LIGHTS];
        let mut lighting: Vec<[f32; 4]> = Vec::new();
        if local {
            for (n, l) in params.lights.iter().enumerate() {
                let d = l.direction.normalize();
                let fwd = -d;
                let r = fwd.any_orthonormal_vector();
                let u = r.cross(fwd);
                let ext = radius * 1.02 + 1e-3;
                let texel = 2.0 * ext / side as f64;
                lights[n] = LightU {
                    direction: v4(d, 0.0),
                    irradiance: [l.irradiance[0], l.irradiance[1], l.irradiance[2], 0.0],
                    shadow: ShadowViewU {
                        origin: v4(centre - fwd * ext, 1.0),
                        right: v4(r, 0.0),
                        up: v4(u, 0.0),
                        forward: v4(fwd, (2.0 * ext) as f32),
                        half: [ext as f32, (1.5 * texel) as f32, (1.5 * texel) as f32, 0.0],
                    },
                };
                let y = sh::eval_vec(object.core_bands, d).map_err(|e| invalid("lights", e.to_string()))?;
                lighting.extend(y.iter().map(|&v| [v as f32, 0.0, 0.0, 0.0]));
                if object.core_nodes > 0 {
                    // The table's four nodes: index bits, weight.
                    let taps = crate::core::table::OctaTable::new(object.core_directions).taps(d);
                    lighting.extend(taps.iter().map(|t| [f32::from_bits(t.node as u32), t.weight as f32, 0.0, 0.0]));
                }
            }
        } else {
            let env = params.environment.as_ref().expect("checked");
            let n = env.coeffs.iter().map(Vec::len).min().unwrap_or(0);
            lighting.extend(
                (0..n).map(|i| [env.coeffs[0][i] as f32, env.coeffs[1][i] as f32, env.coeffs[2][i] as f32, 0.0]),
            );
        }
        let counts_u = if local {
            [counts.core as u32, object.core_nodes as u32, 0, 0]
        } else {
            let n = lighting.len();
            [counts.core as u32, counts.core_env.min(n) as u32, counts.rows as u32, counts.cols.min(n) as u32]
        };
        let frame = FrameU {
            camera,
            size: [w, h, if local { 0 } else { 1 }, if local { params.lights.len() as u32 } else { 0 }],
            flags: [shadows as u32, side, object.stride as u32, object.vertex_count as u32],
            counts: counts_u,
            lights,
        };
        let frame_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("srtf frame"),
            contents: bytemuck::bytes_of(&frame),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::UNIFORM,
        });
        // A uniform buffer of fixed size (`vertex.wgsl`); the counts above
        // never index past it (at most 8 bands, so 64 coefficients per light).
        let n = lighting.len().min(LIGHTING_ENTRIES);
        lighting.truncate(n);
        lighting.resize(LIGHTING_ENTRIES, [0.0; 4]);
        let lighting_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("srtf lighting"),
            contents: bytemuck::cast_slice(&lighting),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let targets_guard = self.targets(ctx, w, h)?;
        let targets = targets_guard.as_ref().expect("just created");
        let layers = if shadows { params.lights.len() as u32 } else { 1 };
        let mut shadow_guard = self.shadow_maps(device, side, layers);
        // The lighting-only passes depend on the object and the lighting, not
        // on the camera: a frame whose digests match the previous frame's
        // keeps their results (an orbiting view, a resize, an exposure change).
        let cache = self.lighting_cache.load(std::sync::atomic::Ordering::Relaxed);
        let profiling = skip != Skip::default();
        let vertex_key = {
            let mut h = blake3::Hasher::new();
            h.update(bytemuck::cast_slice(&[frame.size[2], frame.size[3]]));
            h.update(bytemuck::cast_slice(&frame.counts));
            h.update(bytemuck::cast_slice(&[frame.flags[2], frame.flags[3]]));
            h.update(bytemuck::cast_slice(&lighting));
            h.finalize()
        };
        let shadow_key = {
            let mut h = blake3::Hasher::new();
            h.update(bytemuck::cast_slice(&[side, layers, shadows as u32]));
            for l in &frame.lights[..params.lights.len().min(MAX_LIGHTS)] {
                h.update(bytemuck::bytes_of(&l.shadow));
            }
            (object.id, h.finalize())
        };
        let vertex_cached = {
            let mut k = object.shading_key.lock().unwrap_or_else(|e| e.into_inner());
            let hit = cache && !profiling && *k == Some(vertex_key);
            *k = if profiling || skip.vertex { None } else { Some(vertex_key) };
            hit
        };
        let shadow_cached = {
            let maps = shadow_guard.as_mut().expect("just created");
            let hit = cache && !profiling && maps.key == Some(shadow_key);
            maps.key = if profiling { None } else { Some(shadow_key) };
            hit
        };
        let shadow_maps = shadow_guard.as_ref().expect("just created");

        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("srtf frame") });
        // (1) per-vertex terms.
        let shading_view = object.shading.create_view(&Default::default());
        let core_view = object.core_sh.create_view(&Default::default());
        let transfer_view = object.transfer.create_view(&Default::default());
        let vertex_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("srtf vertex pass"),
            layout: &self.vertex_layout,
            entries: &entries(&[
                frame_buf.as_entire_binding(),
                wgpu::BindingResource::TextureView(&core_view),
                wgpu::BindingResource::TextureView(&transfer_view),
                lighting_buf.as_entire_binding(),
                wgpu::BindingResource::TextureView(&shading_view),
                object.transfer_dims.as_entire_binding(),
            ]),
        });
        if !skip.vertex && !vertex_cached {
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("srtf vertex pass"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.vertex);
            pass.set_bind_group(0, &vertex_bg, &[]);
            pass.dispatch_workgroups((object.vertex_count as u32).div_ceil(64).max(1), 1, 1);
        }
        let raster_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("srtf raster"),
            layout: &self.raster_layout,
            entries: &entries(&[frame_buf.as_entire_binding()]),
        });
        let draw = (object.triangle_count * 3) as u32;
        // (2) shadow maps.
        for l in 0..if skip.shadow_pass || shadow_cached { 0 } else { layers } {
            let view = shadow_maps.texture.create_view(&wgpu::TextureViewDescriptor {
                dimension: Some(wgpu::TextureViewDimension::D2),
                base_array_layer: l,
                array_layer_count: Some(1),
                ..Default::default()
            });
            let pass_buf = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("srtf shadow pass"),
                contents: bytemuck::bytes_of(&[l, 0u32, 0, 0]),
                usage: wgpu::BufferUsages::UNIFORM,
            });
            let pass_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("srtf shadow pass"),
                layout: &self.shadow_layout,
                entries: &entries(&[pass_buf.as_entire_binding()]),
            });
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("srtf shadow map"),
                color_attachments: &[],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if shadows && !skip.shadow_draw {
                pass.set_pipeline(&self.shadow);
                pass.set_bind_group(0, &raster_bg, &[]);
                pass.set_bind_group(1, &pass_bg, &[]);
                pass.set_vertex_buffer(0, object.corners.slice(..));
                pass.draw(0..draw, 0..1);
            }
        }
        // (3) visibility, clearing the frame.
        let out_view = targets.output.create_view(&Default::default());
        {
            let tri_view = targets.triangle.create_view(&Default::default());
            let depth_view = targets.depth.create_view(&Default::default());
            let mut pass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("srtf visibility"),
                color_attachments: &[
                    Some(wgpu::RenderPassColorAttachment {
                        view: &tri_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                    Some(wgpu::RenderPassColorAttachment {
                        view: &out_view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    }),
                ],
                depth_stencil_attachment: Some(wgpu::RenderPassDepthStencilAttachment {
                    view: &depth_view,
                    depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Discard }),
                    stencil_ops: None,
                }),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if !skip.visibility_draw {
                pass.set_pipeline(&self.raster);
                pass.set_bind_group(0, &raster_bg, &[]);
                pass.set_vertex_buffer(0, object.corners.slice(..));
                pass.draw(0..draw, 0..1);
            }
        }
        // (4) the covered pixels.
        let tri_view = targets.triangle.create_view(&Default::default());
        let covered_view = targets.covered_pixels.create_view(&Default::default());
        ctx.queue.write_buffer(&targets.covered, 0, bytemuck::cast_slice(&[0u32, 1, 1, 0]));
        if !skip.compact {
            let compact_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("srtf compaction"),
                layout: &self.compact_layout,
                entries: &entries(&[
                    frame_buf.as_entire_binding(),
                    wgpu::BindingResource::TextureView(&tri_view),
                    targets.covered.as_entire_binding(),
                    wgpu::BindingResource::TextureView(&covered_view),
                ]),
            });
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("srtf compaction"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&self.compact);
            pass.set_bind_group(0, &compact_bg, &[]);
            pass.dispatch_workgroups(w.div_ceil(8), h.div_ceil(8), 1);
        }
        encoder.copy_buffer_to_buffer(&targets.covered, 0, &targets.covered_count, 0, 16);
        // (5) shading, one invocation per covered pixel.
        if !skip.resolve {
            let vertices_view = object.vertices.create_view(&Default::default());
            let triangles_view = object.triangles.create_view(&Default::default());
            let shadow_view = shadow_maps.texture.create_view(&wgpu::TextureViewDescriptor {
                dimension: Some(wgpu::TextureViewDimension::D2Array),
                ..Default::default()
            });
            let resolve_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
                label: Some("srtf resolve"),
                layout: &self.resolve_layout,
                entries: &entries(&[
                    frame_buf.as_entire_binding(),
                    wgpu::BindingResource::TextureView(&vertices_view),
                    wgpu::BindingResource::TextureView(&triangles_view),
                    wgpu::BindingResource::TextureView(&shading_view),
                    wgpu::BindingResource::TextureView(&tri_view),
                    wgpu::BindingResource::TextureView(&shadow_view),
                    wgpu::BindingResource::TextureView(&out_view),
                    wgpu::BindingResource::TextureView(&covered_view),
                    frame_buf.as_entire_binding(),
                    targets.covered_count.as_entire_binding(),
                ]),
            });
            // The material's one-light pipeline, or one for this light count
            // (compiled on its first frame).
            let shading = Shading::of(local, shadows);
            let lights = if local { params.lights.len().min(MAX_LIGHTS) as u32 } else { 1 };
            let pipeline = if lights == 1 {
                material.resolve[shading as usize].clone()
            } else {
                self.resolve_pipeline(device, material.layout, shading, lights)?
            };
            let mut pass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("srtf resolve"),
                timestamp_writes: None,
            });
            pass.set_pipeline(&pipeline);
            pass.set_bind_group(0, &resolve_bg, &[]);
            pass.set_bind_group(1, &material.bind_group, &[]);
            pass.dispatch_workgroups_indirect(&targets.covered, 0);
        }
        targets.readback.encode_copy(&mut encoder, &targets.output)?;
        let tri_row = padded_bytes_per_row(w, 4);
        if triangles {
            encoder.copy_texture_to_buffer(
                targets.triangle.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: &targets.triangle_readback,
                    layout: wgpu::TexelCopyBufferLayout {
                        offset: 0,
                        bytes_per_row: Some(tri_row),
                        rows_per_image: Some(h),
                    },
                },
                wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
            );
        }
        ctx.queue.submit([encoder.finish()]);
        device.poll(wgpu::PollType::wait_indefinitely()).map_err(ReadbackError::from)?;
        let rendered = Instant::now();
        let image = targets.readback.finish(device)?;
        let triangle = if triangles {
            let slice = targets.triangle_readback.slice(..);
            let (tx, rx) = std::sync::mpsc::sync_channel(1);
            slice.map_async(wgpu::MapMode::Read, move |r| drop(tx.send(r)));
            device.poll(wgpu::PollType::wait_indefinitely()).map_err(ReadbackError::from)?;
            rx.recv().unwrap_or(Err(wgpu::BufferAsyncError)).map_err(ReadbackError::from)?;
            let ids = {
                let view = slice.get_mapped_range().map_err(|_| ReadbackError::from(wgpu::BufferAsyncError))?;
                let mut ids = Vec::with_capacity((w * h) as usize);
                for row in 0..h as usize {
                    let r = &view[row * tri_row as usize..row * tri_row as usize + 4 * w as usize];
                    ids.extend(r.chunks_exact(4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]])));
                }
                ids
            };
            targets.triangle_readback.unmap();
            Some(ids)
        } else {
            None
        };
        let done = Instant::now();
        Ok(GpuFrame {
            image,
            triangle,
            times: FrameTimes {
                render_ms: (rendered - started).as_secs_f64() * 1e3,
                readback_ms: (done - rendered).as_secs_f64() * 1e3,
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_hold_each_domain_index_s_layers_together() {
        use crate::compress::quant::{Packed, Shape};
        // Two units of 6 maps (two layers each) over 3 values, in unorm8;
        // each byte holds its own index in the asset's layout.
        let shape = Shape { units: 2, scalars: 6, width: 3, height: 1 };
        let a = Packed {
            format: Format::Unorm8,
            shape,
            scale: vec![1.0; 12],
            offset: vec![0.0; 12],
            values: vec![0.0; 36],
            texels: (0..shape.lanes()).map(|l| l as u8).collect(),
        };
        let r = records(&a);
        assert_eq!(r.len(), a.texels.len());
        for unit in 0..2 {
            for i in 0..3 {
                for s in 0..6 {
                    // Record (unit, i), layer s / 4, lane s % 4.
                    let at = ((unit * 3 + i) * 2 + s / 4) * 4 + s % 4;
                    assert_eq!(r[at] as usize, shape.lane(unit * 6 + s, i), "unit {unit} i {i} map {s}");
                }
            }
        }
    }

    #[test]
    fn tap_records_hold_each_view_block_s_core_and_maps() {
        use crate::compress::quant::{Packed, Shape};
        // Each byte holds its own index mod 251, so a byte out of place shows.
        let packed = |format: Format, shape: Shape| Packed {
            format,
            shape,
            scale: vec![1.0; shape.maps()],
            offset: vec![0.0; shape.maps()],
            values: vec![0.0; shape.maps() * shape.len()],
            texels: (0..shape.lanes() * format.bytes()).map(|b| (b % 251) as u8).collect(),
        };
        let nt = 5;
        // A 3 x 3 view grid in blocks of 2 (four groups, the edge ones
        // smaller), unorm8 core (RGB), unorm16 maps of 6 scalars (two layers).
        for (n, block, groups) in [(3, 2, 4), (3, 1, 9), (1, 1, 1)] {
            let core = packed(Format::Unorm8, Shape { units: n * n, scalars: 3, width: nt, height: 1 });
            let maps = packed(Format::Unorm16, Shape { units: groups, scalars: 6, width: nt, height: 1 });
            let r = tap_records(&maps, &core, n, block).unwrap();
            // 4 x 4 core bytes + 4 x 2 layers x 8 bytes = 80 bytes a record.
            let record = 80;
            let nb = (n - 1).max(1);
            assert_eq!(r.len(), nb * nb * nt * record, "n {n}");
            let group_of = crate::compress::local::view_groups(n, block).0;
            for bi in 0..nb {
                for ai in 0..nb {
                    for t in 0..nt {
                        let at = ((bi * nb + ai) * nt + t) * record;
                        for c in 0..4 {
                            let v = (bi + c / 2).min(n - 1) * n + (ai + c % 2).min(n - 1);
                            for j in 0..3 {
                                let lane = core.shape.lane(v * 3 + j, t);
                                assert_eq!(
                                    r[at + c * 4 + j],
                                    core.texels[lane],
                                    "n {n} block {bi},{ai} t {t} corner {c}"
                                );
                            }
                            for s in 0..6 {
                                let lane = maps.shape.lane(group_of[v] * 6 + s, t);
                                let o = at + 16 + (c * 2 + s / 4) * 8 + (s % 4) * 2;
                                assert_eq!(r[o..o + 2], maps.texels[2 * lane..2 * lane + 2], "map {s} corner {c}");
                            }
                        }
                    }
                }
            }
        }
        // A core that is not one layer per view is refused, not misread.
        let core = packed(Format::Unorm8, Shape { units: 4, scalars: 3, width: nt, height: 1 });
        let maps = packed(Format::Unorm8, Shape { units: 9, scalars: 4, width: nt, height: 1 });
        assert!(tap_records(&maps, &core, 3, 1).is_err());
    }

    #[test]
    fn linear_textures_take_whole_rows_and_refuse_what_does_not_fit() {
        // One row for nothing (a binding may not be empty) and for a full row.
        assert_eq!(linear_rows(0, 16384), Ok(1));
        assert_eq!(linear_rows(LINEAR_WIDTH, 16384), Ok(1));
        assert_eq!(linear_rows(LINEAR_WIDTH + 1, 16384), Ok(2));
        // The largest texture holds exactly `LINEAR_WIDTH x side` elements.
        assert_eq!(linear_rows(LINEAR_WIDTH * 8192, 8192), Ok(8192));
        assert_eq!(linear_rows(LINEAR_WIDTH * 8192 + 1, 8192), Err(LINEAR_WIDTH * 8192));
        // A device whose textures are narrower than a row holds nothing.
        assert_eq!(linear_rows(1, LINEAR_WIDTH - 1), Err(0));
    }
}
