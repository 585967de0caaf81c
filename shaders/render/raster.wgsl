// Visibility pass of the SRTF renderer: rasterises the object's triangles
// (a non-indexed draw of 3 x triangles vertices from the corner positions'
// vertex buffer, `GpuObject::corners`) and writes, per pixel, the front-facing triangle
// seen (its index + 1; 0 is background); `resolve.wgsl` intersects the
// pixel's ray with it for the barycentrics (one target instead of two, no
// interpolated attributes for the rasteriser to set up). Back faces are
// culled (`Renderer::new`), so a pixel
// shows the first front face along its ray, as the CPU renderers' rays
// (`Bvh::intersect_front`) and the reference's camera rays see it; culling
// also spares the rasteriser half the triangles of a closed mesh (local
// frames 15 % cheaper). Shading is deferred to `resolve.wgsl`, so each
// covered pixel is shaded once.
#import shared/render.wgsl

// The frame as a uniform, for the camera and the lights: on llvmpipe a
// uniform load is one load for all lanes, a storage load a loop over them.
// (Nothing here steers control flow: llvmpipe compiles a variant of a
// shader per value of a uniform that does.)
@group(0) @binding(0) var<uniform> frame_u: Frame;

struct VsOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) @interpolate(flat) triangle: u32,
}

@vertex
fn vs_main(@builtin(vertex_index) vi: u32, @location(0) position: vec4<f32>) -> VsOut {
    var out: VsOut;
    out.clip = camera_clip(frame_u.camera, position.xyz);
    out.triangle = vi / 3u + 1u;
    return out;
}

@fragment
fn fs_main(in: VsOut) -> @location(0) u32 {
    return in.triangle;
}

// The shadow pass: depth only, from light `shadow_light` (a push of the
// layer index through the uniform below).
struct ShadowPass {
    light: vec4<u32>,
}
@group(1) @binding(0) var<uniform> shadow_pass: ShadowPass;

@vertex
fn vs_shadow(@location(0) position: vec4<f32>) -> @builtin(position) vec4<f32> {
    return shadow_clip(frame_u.lights[shadow_pass.light.x].shadow, position.xyz);
}
