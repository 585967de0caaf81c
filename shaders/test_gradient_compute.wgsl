// Compute pass of the test pattern: one invocation per pixel writes
// `test_pattern` into a storage texture (the shape deferred shading in a
// compute pass will take).
#import shared/test_pattern.wgsl

@group(0) @binding(0) var<uniform> params: TestPatternParams;
@group(0) @binding(1) var output: texture_storage_2d<rgba16float, write>;

@compute @workgroup_size(8, 8, 1)
fn cs_main(@builtin(global_invocation_id) id: vec3<u32>) {
    if any(id.xy >= params.size) {
        return;
    }
    textureStore(output, id.xy, test_pattern(id.xy, params.size));
}
