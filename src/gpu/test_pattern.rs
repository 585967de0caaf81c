//! The test pattern: a colour that is an analytic function of the pixel
//! coordinate, drawn by a render pass (`shaders/test_gradient.wgsl`, a
//! fullscreen triangle) and by a compute pass
//! (`shaders/test_gradient_compute.wgsl`, a storage texture), with its CPU
//! twin [`pattern`]. It proves the path shader -> offscreen target -> padded
//! readback -> [`Image`] for any size, and its timings are the baseline for
//! the renderer's benchmark.

use std::time::{Duration, Instant};

use wgpu::util::DeviceExt;

use super::readback::{FrameFormat, Readback, ReadbackError, create_target};
use super::shaders::{self, ShaderError};
use crate::image_io::Image;

/// The pattern's parameters, a uniform buffer. Keep in sync with
/// `TestPatternParams` in `shaders/shared/test_pattern.wgsl`.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TestPatternParams {
    /// Image size (width, height), pixels.
    pub size: [u32; 2],
}

/// The pattern at pixel `(x, y)` (top-left origin, y down) of a `width x
/// height` image, RGBA: the CPU twin of `test_pattern` in
/// `shaders/shared/test_pattern.wgsl`, in the same f32 operations.
pub fn pattern(x: u32, y: u32, width: u32, height: u32) -> [f32; 4] {
    let u = (x as f32 + 0.5) / width as f32;
    let v = (y as f32 + 0.5) / height as f32;
    let checker = ((x >> 3) + (y >> 3)) & 1;
    let blue = if checker == 1 { 0.75 } else { 0.25 };
    [4.0 * u * u, v, blue, 1.0]
}

/// The whole pattern as an [`Image`] (alpha dropped).
pub fn pattern_image(width: u32, height: u32) -> Image {
    let mut data = Vec::with_capacity(width as usize * height as usize);
    for y in 0..height {
        for x in 0..width {
            let [r, g, b, _] = pattern(x, y, width, height);
            data.push([r, g, b]);
        }
    }
    Image { width: width as usize, height: height as usize, data }
}

/// Which pass draws the pattern.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PatternPass {
    /// A render pipeline drawing a fullscreen triangle into a colour attachment.
    Render,
    /// A compute pipeline writing a storage texture (Rgba16Float only).
    Compute,
}

/// Errors drawing the pattern.
#[derive(Debug, thiserror::Error)]
pub enum PatternError {
    /// A shader could not be composed.
    #[error(transparent)]
    Shader(#[from] ShaderError),
    /// The target or its readback failed.
    #[error(transparent)]
    Readback(#[from] ReadbackError),
    /// The pass cannot write this format.
    #[error("the {pass:?} pass of the test pattern cannot write {format:?}")]
    Format {
        /// The pass asked for.
        pass: PatternPass,
        /// The target's format.
        format: wgpu::TextureFormat,
    },
}

/// The storage format the compute pass writes (fixed in its WGSL).
pub const COMPUTE_FORMAT: FrameFormat = FrameFormat::Rgba16Float;

/// Wall-clock times of one frame, measured on the device thread.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameTimes {
    /// Recording and submitting the pass and waiting for the GPU to finish it.
    pub render: Duration,
    /// Copying the target to the staging buffer, mapping it, and converting
    /// to an [`Image`].
    pub readback: Duration,
}

/// The test pattern's pipelines, built once per device.
#[derive(Debug)]
pub struct TestPattern {
    render_f16: wgpu::RenderPipeline,
    render_f32: wgpu::RenderPipeline,
    compute: wgpu::ComputePipeline,
}

impl TestPattern {
    /// Compiles the shaders and builds the pipelines.
    pub fn new(device: &wgpu::Device) -> Result<TestPattern, ShaderError> {
        let render_module = shaders::module(device, "test_gradient.wgsl")?;
        let render = |format: FrameFormat| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some("test pattern render"),
                layout: None,
                vertex: wgpu::VertexState {
                    module: &render_module,
                    entry_point: Some("vs_main"),
                    compilation_options: Default::default(),
                    buffers: &[],
                },
                primitive: wgpu::PrimitiveState::default(),
                depth_stencil: None,
                multisample: wgpu::MultisampleState::default(),
                fragment: Some(wgpu::FragmentState {
                    module: &render_module,
                    entry_point: Some("fs_main"),
                    compilation_options: Default::default(),
                    targets: &[Some(wgpu::ColorTargetState {
                        format: format.wgpu(),
                        blend: None,
                        write_mask: wgpu::ColorWrites::ALL,
                    })],
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let compute_module = shaders::module(device, "test_gradient_compute.wgsl")?;
        let compute = device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
            label: Some("test pattern compute"),
            layout: None,
            module: &compute_module,
            entry_point: Some("cs_main"),
            compilation_options: Default::default(),
            cache: None,
        });
        Ok(TestPattern {
            render_f16: render(FrameFormat::Rgba16Float),
            render_f32: render(FrameFormat::Rgba32Float),
            compute,
        })
    }

    /// Records the pattern into `target` (a texture from
    /// [`create_target`]) with the chosen pass.
    pub fn encode(
        &self,
        device: &wgpu::Device,
        encoder: &mut wgpu::CommandEncoder,
        pass: PatternPass,
        target: &wgpu::Texture,
    ) -> Result<(), PatternError> {
        let format = FrameFormat::from_wgpu(target.format());
        let params = TestPatternParams { size: [target.width(), target.height()] };
        let uniform = device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("test pattern params"),
            contents: bytemuck::bytes_of(&params),
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let view = target.create_view(&wgpu::TextureViewDescriptor::default());
        match (pass, format) {
            (PatternPass::Render, Some(format)) => {
                let pipeline = match format {
                    FrameFormat::Rgba16Float => &self.render_f16,
                    FrameFormat::Rgba32Float => &self.render_f32,
                };
                let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("test pattern render"),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &[wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() }],
                });
                let mut rpass = encoder.begin_render_pass(&wgpu::RenderPassDescriptor {
                    label: Some("test pattern render"),
                    color_attachments: &[Some(wgpu::RenderPassColorAttachment {
                        view: &view,
                        depth_slice: None,
                        resolve_target: None,
                        ops: wgpu::Operations {
                            load: wgpu::LoadOp::Clear(wgpu::Color::TRANSPARENT),
                            store: wgpu::StoreOp::Store,
                        },
                    })],
                    depth_stencil_attachment: None,
                    timestamp_writes: None,
                    occlusion_query_set: None,
                    multiview_mask: None,
                });
                rpass.set_pipeline(pipeline);
                rpass.set_bind_group(0, &bind_group, &[]);
                rpass.draw(0..3, 0..1);
            }
            (PatternPass::Compute, Some(COMPUTE_FORMAT)) => {
                let bind_group = device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("test pattern compute"),
                    layout: &self.compute.get_bind_group_layout(0),
                    entries: &[
                        wgpu::BindGroupEntry { binding: 0, resource: uniform.as_entire_binding() },
                        wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&view) },
                    ],
                });
                let mut cpass = encoder.begin_compute_pass(&wgpu::ComputePassDescriptor {
                    label: Some("test pattern compute"),
                    timestamp_writes: None,
                });
                cpass.set_pipeline(&self.compute);
                cpass.set_bind_group(0, &bind_group, &[]);
                // Workgroups of 8 x 8 (the WGSL's workgroup_size); the shader skips the overhang.
                cpass.dispatch_workgroups(target.width().div_ceil(8), target.height().div_ceil(8), 1);
            }
            _ => return Err(PatternError::Format { pass, format: target.format() }),
        }
        Ok(())
    }

    /// Draws the pattern into `target` with `pass`, reads it back through
    /// `readback` (of the same shape; both can be reused frame after frame,
    /// as a renderer would), and returns the image with its timings.
    pub fn draw(
        &self,
        device: &wgpu::Device,
        queue: &wgpu::Queue,
        pass: PatternPass,
        target: &wgpu::Texture,
        readback: &Readback,
    ) -> Result<(Image, FrameTimes), PatternError> {
        let start = Instant::now();
        let mut encoder =
            device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("test pattern") });
        self.encode(device, &mut encoder, pass, target)?;
        queue.submit([encoder.finish()]);
        device.poll(wgpu::PollType::wait_indefinitely()).map_err(ReadbackError::from)?;
        let rendered = Instant::now();
        let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("readback") });
        readback.encode_copy(&mut encoder, target)?;
        queue.submit([encoder.finish()]);
        let image = readback.finish(device)?;
        Ok((image, FrameTimes { render: rendered - start, readback: rendered.elapsed() }))
    }
}

/// One-call form: builds the pipelines, a target and a readback, and draws
/// one `width x height` frame of `format` with `pass`.
pub fn render_test_pattern(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    pass: PatternPass,
    width: u32,
    height: u32,
    format: FrameFormat,
) -> Result<(Image, FrameTimes), PatternError> {
    let pattern = TestPattern::new(device)?;
    let target = create_target(device, width, height, format, wgpu::TextureUsages::empty())?;
    let readback = Readback::new(device, width, height, format)?;
    pattern.draw(device, queue, pass, &target, &readback)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pattern_is_distinct_per_row_and_column() {
        let (w, h) = (317, 123);
        let img = pattern_image(w, h);
        assert_eq!(img.get(0, 0), [4.0 * (0.5 / 317.0f32).powi(2), 0.5 / 123.0, 0.25]);
        assert_eq!(img.get(8, 0)[2], 0.75);
        assert_eq!(img.get(8, 8)[2], 0.25);
        for x in 1..w as usize {
            assert!(img.get(x, 0)[0] > img.get(x - 1, 0)[0]);
        }
        for y in 1..h as usize {
            assert!(img.get(0, y)[1] > img.get(0, y - 1)[1]);
        }
        assert!(img.get(w as usize - 1, 0)[0] > 3.9);
    }
}
