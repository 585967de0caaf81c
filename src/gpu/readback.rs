//! Offscreen frames and their way back to the CPU: float render targets of
//! any width and height, copied to a buffer whose rows are padded to
//! `wgpu::COPY_BYTES_PER_ROW_ALIGNMENT` (256 bytes), mapped, unpadded and
//! converted to the crate's [`Image`] (linear RGB f32, row 0 at the top,
//! alpha dropped), ready for [`crate::image_io::write_exr`] or
//! [`crate::image_io::write_png`].
//!
//! A [`Readback`] owns its staging buffer, so a renderer that draws frame
//! after frame of one size reuses it; [`read_texture`] is the one-call form.

use std::sync::mpsc;

use half::slice::HalfFloatSliceExt;

use crate::Rgb;
use crate::image_io::{Image, MAX_SIDE};

/// Errors reading a frame back.
#[derive(Debug, thiserror::Error)]
pub enum ReadbackError {
    /// A side is 0 or larger than [`MAX_SIDE`].
    #[error("frame of {width} x {height} pixels: both sides must be in 1..={MAX_SIDE}")]
    Size {
        /// Width, pixels.
        width: u32,
        /// Height, pixels.
        height: u32,
    },
    /// The texture's format is not one of the [`FrameFormat`]s.
    #[error("texture format {0:?} cannot be read back as a frame (use Rgba16Float or Rgba32Float)")]
    Format(wgpu::TextureFormat),
    /// The texture does not match the readback's size or format.
    #[error("texture of {actual:?} does not match the readback's {expected:?}")]
    Mismatch {
        /// The readback's (width, height, format).
        expected: (u32, u32, FrameFormat),
        /// The texture's (width, height, format).
        actual: (u32, u32, wgpu::TextureFormat),
    },
    /// Mapping the staging buffer failed.
    #[error("mapping the readback buffer failed: {0}")]
    Map(#[from] wgpu::BufferAsyncError),
    /// Waiting for the GPU failed.
    #[error("waiting for the GPU failed: {0}")]
    Poll(#[from] wgpu::PollError),
}

/// The formats a frame can be rendered to and read back from: both hold
/// linear values and more than 8 bits, so HDR radiance survives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FrameFormat {
    /// Four IEEE half floats (8 bytes a pixel): 11 significant bits.
    Rgba16Float,
    /// Four IEEE single floats (16 bytes a pixel).
    Rgba32Float,
}

impl FrameFormat {
    /// The wgpu texture format.
    pub fn wgpu(self) -> wgpu::TextureFormat {
        match self {
            FrameFormat::Rgba16Float => wgpu::TextureFormat::Rgba16Float,
            FrameFormat::Rgba32Float => wgpu::TextureFormat::Rgba32Float,
        }
    }

    /// The frame format of a wgpu texture format, if it is one.
    pub fn from_wgpu(format: wgpu::TextureFormat) -> Option<FrameFormat> {
        match format {
            wgpu::TextureFormat::Rgba16Float => Some(FrameFormat::Rgba16Float),
            wgpu::TextureFormat::Rgba32Float => Some(FrameFormat::Rgba32Float),
            _ => None,
        }
    }

    /// Bytes a pixel.
    pub fn bytes_per_pixel(self) -> u32 {
        match self {
            FrameFormat::Rgba16Float => 8,
            FrameFormat::Rgba32Float => 16,
        }
    }
}

/// Bytes a row of `width` pixels takes in a texture-to-buffer copy: the
/// unpadded size rounded up to `wgpu::COPY_BYTES_PER_ROW_ALIGNMENT`.
pub fn padded_bytes_per_row(width: u32, bytes_per_pixel: u32) -> u32 {
    (width * bytes_per_pixel).next_multiple_of(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT)
}

fn check_size(width: u32, height: u32) -> Result<(), ReadbackError> {
    let side_ok = |s: u32| (1..=MAX_SIDE as u32).contains(&s);
    if side_ok(width) && side_ok(height) { Ok(()) } else { Err(ReadbackError::Size { width, height }) }
}

/// A 2D render target of `format`, usable as a colour attachment, a storage
/// texture (compute passes) and a copy source, plus any `extra` usages.
pub fn create_target(
    device: &wgpu::Device,
    width: u32,
    height: u32,
    format: FrameFormat,
    extra: wgpu::TextureUsages,
) -> Result<wgpu::Texture, ReadbackError> {
    check_size(width, height)?;
    Ok(device.create_texture(&wgpu::TextureDescriptor {
        label: Some("srtf frame"),
        size: wgpu::Extent3d { width, height, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format: format.wgpu(),
        usage: wgpu::TextureUsages::RENDER_ATTACHMENT
            | wgpu::TextureUsages::STORAGE_BINDING
            | wgpu::TextureUsages::COPY_SRC
            | extra,
        view_formats: &[],
    }))
}

/// Converts rows of `padded_bytes_per_row` bytes holding `width` RGBA pixels
/// of `format` (native byte order, as the GPU wrote them) into an [`Image`],
/// dropping the padding at the end of each row and the alpha channel.
/// `bytes` must hold at least `height` rows (the last may be unpadded).
pub fn decode_padded(bytes: &[u8], width: u32, height: u32, padded_bytes_per_row: u32, format: FrameFormat) -> Image {
    let (w, h, stride) = (width as usize, height as usize, padded_bytes_per_row as usize);
    let bpp = format.bytes_per_pixel() as usize;
    let mut data: Vec<Rgb> = Vec::with_capacity(w * h);
    let mut row_f32 = vec![0f32; 4 * w];
    for row in 0..h {
        let pixels = &bytes[row * stride..row * stride + w * bpp];
        match format {
            FrameFormat::Rgba16Float => {
                // The slice conversion uses F16C/NEON where the CPU has them;
                // rows of a mapped buffer are aligned, other bytes may not be.
                match bytemuck::try_cast_slice::<u8, half::f16>(pixels) {
                    Ok(halves) => halves.convert_to_f32_slice(&mut row_f32),
                    Err(_) => {
                        for (d, p) in row_f32.iter_mut().zip(pixels.chunks_exact(2)) {
                            *d = half::f16::from_ne_bytes([p[0], p[1]]).to_f32();
                        }
                    }
                }
            }
            FrameFormat::Rgba32Float => {
                for (d, p) in row_f32.iter_mut().zip(pixels.chunks_exact(4)) {
                    *d = f32::from_ne_bytes([p[0], p[1], p[2], p[3]]);
                }
            }
        }
        data.extend(row_f32.chunks_exact(4).map(|p| [p[0], p[1], p[2]]));
    }
    Image { width: w, height: h, data }
}

/// A staging buffer for reading back frames of one size and format.
#[derive(Debug)]
pub struct Readback {
    buffer: wgpu::Buffer,
    width: u32,
    height: u32,
    format: FrameFormat,
    padded_bytes_per_row: u32,
}

impl Readback {
    /// A staging buffer for `width x height` frames of `format`.
    pub fn new(device: &wgpu::Device, width: u32, height: u32, format: FrameFormat) -> Result<Readback, ReadbackError> {
        check_size(width, height)?;
        let padded_bytes_per_row = padded_bytes_per_row(width, format.bytes_per_pixel());
        let buffer = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("srtf readback"),
            size: u64::from(padded_bytes_per_row) * u64::from(height),
            usage: wgpu::BufferUsages::COPY_DST | wgpu::BufferUsages::MAP_READ,
            mapped_at_creation: false,
        });
        Ok(Readback { buffer, width, height, format, padded_bytes_per_row })
    }

    /// The frame size, pixels, and format this readback takes.
    pub fn shape(&self) -> (u32, u32, FrameFormat) {
        (self.width, self.height, self.format)
    }

    /// Bytes a row takes in the staging buffer (a multiple of 256).
    pub fn padded_bytes_per_row(&self) -> u32 {
        self.padded_bytes_per_row
    }

    /// Records the copy of `texture` (mip 0, layer 0) into the staging buffer.
    pub fn encode_copy(
        &self,
        encoder: &mut wgpu::CommandEncoder,
        texture: &wgpu::Texture,
    ) -> Result<(), ReadbackError> {
        let actual = (texture.width(), texture.height(), texture.format());
        if (actual.0, actual.1, FrameFormat::from_wgpu(actual.2)) != (self.width, self.height, Some(self.format)) {
            return Err(ReadbackError::Mismatch { expected: self.shape(), actual });
        }
        encoder.copy_texture_to_buffer(
            texture.as_image_copy(),
            wgpu::TexelCopyBufferInfo {
                buffer: &self.buffer,
                layout: wgpu::TexelCopyBufferLayout {
                    offset: 0,
                    bytes_per_row: Some(self.padded_bytes_per_row),
                    rows_per_image: Some(self.height),
                },
            },
            wgpu::Extent3d { width: self.width, height: self.height, depth_or_array_layers: 1 },
        );
        Ok(())
    }

    /// Maps the staging buffer once the copy recorded by
    /// [`Readback::encode_copy`] has been submitted, waits for the GPU, and
    /// converts it to an [`Image`]. The buffer is unmapped again, ready for
    /// the next frame.
    pub fn finish(&self, device: &wgpu::Device) -> Result<Image, ReadbackError> {
        let slice = self.buffer.slice(..);
        let (tx, rx) = mpsc::sync_channel(1);
        slice.map_async(wgpu::MapMode::Read, move |result| drop(tx.send(result)));
        device.poll(wgpu::PollType::wait_indefinitely())?;
        // The callback has run once the wait returns; a missing message means
        // the mapping was dropped, which `BufferAsyncError` describes.
        rx.recv().unwrap_or(Err(wgpu::BufferAsyncError))?;
        let image = {
            let view = slice.get_mapped_range().map_err(|_| wgpu::BufferAsyncError)?;
            decode_padded(&view, self.width, self.height, self.padded_bytes_per_row, self.format)
        };
        self.buffer.unmap();
        Ok(image)
    }
}

/// Reads `texture` (a [`FrameFormat`] 2D texture with `COPY_SRC` usage) back
/// as an [`Image`]: creates a [`Readback`], submits the copy and waits.
pub fn read_texture(
    device: &wgpu::Device,
    queue: &wgpu::Queue,
    texture: &wgpu::Texture,
) -> Result<Image, ReadbackError> {
    let format = FrameFormat::from_wgpu(texture.format()).ok_or(ReadbackError::Format(texture.format()))?;
    let readback = Readback::new(device, texture.width(), texture.height(), format)?;
    let mut encoder = device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("srtf readback") });
    readback.encode_copy(&mut encoder, texture)?;
    queue.submit([encoder.finish()]);
    readback.finish(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_padded_to_256_bytes() {
        assert_eq!(padded_bytes_per_row(1, 8), 256);
        assert_eq!(padded_bytes_per_row(32, 8), 256);
        assert_eq!(padded_bytes_per_row(33, 8), 512);
        assert_eq!(padded_bytes_per_row(317, 8), 2560);
        assert_eq!(padded_bytes_per_row(317, 16), 5120);
        assert_eq!(padded_bytes_per_row(512, 16), 8192);
    }

    #[test]
    fn decoding_drops_padding_and_alpha() {
        // 3 x 2 pixels of Rgba32Float in rows of 256 bytes: pixel (x, y) = (x, y, x + 10 y, 9).
        let (w, h, stride) = (3u32, 2u32, 256u32);
        let mut bytes = vec![0xffu8; (stride * (h - 1) + w * 16) as usize];
        for y in 0..h {
            for x in 0..w {
                let at = (y * stride + x * 16) as usize;
                for (i, v) in [x as f32, y as f32, (x + 10 * y) as f32, 9.0].iter().enumerate() {
                    bytes[at + 4 * i..at + 4 * i + 4].copy_from_slice(&v.to_ne_bytes());
                }
            }
        }
        let image = decode_padded(&bytes, w, h, stride, FrameFormat::Rgba32Float);
        assert_eq!((image.width, image.height), (3, 2));
        assert_eq!(image.get(2, 1), [2.0, 1.0, 12.0]);
        assert_eq!(image.get(0, 0), [0.0, 0.0, 0.0]);

        // Rgba16Float, both through the aligned fast path and from an odd offset.
        let mut half_bytes = vec![0u8; 1 + 256 + 8];
        let one_half = half::f16::from_f32(0.5).to_ne_bytes();
        half_bytes[1 + 256..1 + 258].copy_from_slice(&one_half);
        let expected = vec![[0.0; 3], [0.5, 0.0, 0.0]];
        assert_eq!(decode_padded(&half_bytes[1..], 1, 2, 256, FrameFormat::Rgba16Float).data, expected);
        let aligned: Vec<u8> = half_bytes[1..].to_vec();
        assert_eq!(decode_padded(&aligned, 1, 2, 256, FrameFormat::Rgba16Float).data, expected);
    }

    #[test]
    fn sizes_are_checked() {
        assert!(check_size(317, 123).is_ok());
        assert!(matches!(check_size(0, 5), Err(ReadbackError::Size { .. })));
        assert!(check_size(MAX_SIDE as u32 + 1, 5).is_err());
    }
}
