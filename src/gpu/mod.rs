//! The GPU side: the only module that touches wgpu.
//!
//! - [`device`]: the one owner of the device, a thread fed by a bounded job
//!   channel, and the adapter choice (hardware first, Mesa's lavapipe accepted).
//! - [`readback`]: float render targets of any size and their padded copy
//!   back to an [`Image`](crate::image_io::Image).
//! - [`shaders`]: the WGSL files under `shaders/`, compiled in, with `#import`.
//! - [`test_pattern`]: an analytic pattern drawn by a render and a compute
//!   pass, with its CPU twin: the end-to-end check of the path above.
//!
//! Everything below [`device`] takes `&wgpu::Device, &wgpu::Queue`, so a job
//! on the device thread, or a test, passes its own.

pub mod device;
pub mod readback;
pub mod shaders;
pub mod test_pattern;

pub use device::{Gpu, GpuContext, GpuError, GpuOptions, JobHandle};
pub use readback::{FrameFormat, Readback, ReadbackError, read_texture};
