// Compaction pass of the SRTF renderer, between the visibility pass and the
// shading pass: lists the covered pixels so that the shading pass
// (`resolve.wgsl`, dispatched indirectly over the list) runs one invocation
// per covered pixel (the visibility pass cleared the frame: this pass's
// per-lane stores of the background's zeros were half of its 9 % of a
// frame's samples under perf; the clear added about 2 % on the rasteriser's
// threads). llvmpipe
// runs a shader in 8-lane SIMD groups and executes both sides of a branch
// that differs between lanes, so an early return on background pixels saved
// nothing: every pixel of the frame paid for the whole shading.
#import shared/render.wgsl

@group(0) @binding(0) var<storage, read> frame: Frame;
@group(0) @binding(1) var vis_triangle: texture_2d<u32>;
@group(0) @binding(2) var<storage, read_write> covered: CoveredList;
@group(0) @binding(3) var covered_pixels: texture_storage_2d<r32uint, write>;

@compute @workgroup_size(8, 8, 1)
fn cs_main(@builtin(global_invocation_id) id: vec3<u32>) {
    // The target is the frame's size: its bounds from the texture, not
    // from a buffer (on llvmpipe a storage-buffer load is a loop over the
    // lanes, even of one value for all).
    if any(id.xy >= textureDimensions(vis_triangle)) || textureLoad(vis_triangle, id.xy, 0).x == 0u {
        return;
    }
    let i = atomicAdd(&covered.count, 1u);
    textureStore(covered_pixels, linear_texel(i), vec4<u32>((id.y << 16u) | id.x, 0u, 0u, 0u));
    if i % COVERED_GROUP == 0u {
        atomicAdd(&covered.groups, 1u);
    }
}
