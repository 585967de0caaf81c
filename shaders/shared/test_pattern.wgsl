// The analytic test pattern: a colour that is a function of the integer pixel
// coordinate (origin at the top-left corner, x right, y down) and the image size.
// Its CPU twin is `srtf::gpu::test_pattern::pattern`; keep the two in sync.
//
// red   = 4 u^2 with u = (x + 0.5) / width: 0..4, so float targets are needed,
//         and distinct in every column, so a shifted or padded row shows;
// green = (y + 0.5) / height: distinct in every row, so a flipped image shows;
// blue  = 0.25 or 0.75 in an 8-pixel checkerboard: exact in every format;
// alpha = 1.

// The pattern's parameters. Keep in sync with `TestPatternParams` in
// src/gpu/test_pattern.rs.
struct TestPatternParams {
    // Image size, pixels.
    size: vec2<u32>,
}

fn test_pattern(pixel: vec2<u32>, size: vec2<u32>) -> vec4<f32> {
    let u = (f32(pixel.x) + 0.5) / f32(size.x);
    let v = (f32(pixel.y) + 0.5) / f32(size.y);
    let checker = ((pixel.x >> 3u) + (pixel.y >> 3u)) & 1u;
    let blue = select(0.25, 0.75, checker == 1u);
    return vec4<f32>(4.0 * u * u, v, blue, 1.0);
}
