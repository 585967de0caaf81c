// Render pass of the test pattern: a fullscreen triangle whose fragments
// evaluate `test_pattern` at their pixel. Proves the path from a render
// pipeline through an offscreen target to readback.
#import shared/test_pattern.wgsl

@group(0) @binding(0) var<uniform> params: TestPatternParams;

// One triangle covering the viewport: vertices (-1, -1), (3, -1), (-1, 3) in
// clip space, no vertex buffer.
@vertex
fn vs_main(@builtin(vertex_index) index: u32) -> @builtin(position) vec4<f32> {
    let x = f32((index << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(index & 2u) * 2.0 - 1.0;
    return vec4<f32>(x, y, 0.0, 1.0);
}

// `position.xy` is the pixel centre (x + 0.5, y + 0.5), top-left origin.
@fragment
fn fs_main(@builtin(position) position: vec4<f32>) -> @location(0) vec4<f32> {
    return test_pattern(vec2<u32>(position.xy), params.size);
}
