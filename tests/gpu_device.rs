//! The GPU foundation on a real adapter (Mesa's lavapipe where there is no
//! GPU): device start, the odd-size render and compute paths against their
//! CPU twin, the job channel under load and its back-pressure.
//!
//! Without an adapter each test prints a loud message and returns, except
//! under `CI=true` (set by `.ci/run`), where it fails.

use std::sync::mpsc;
use std::time::{Duration, Instant};

use srtf::gpu::readback::create_target;
use srtf::gpu::test_pattern::{PatternPass, TestPattern, pattern_image, render_test_pattern};
use srtf::gpu::{FrameFormat, Gpu, GpuError, GpuOptions, Readback};
use srtf::image_io::{Image, read_exr, write_exr, write_png};

/// An odd size: 317 pixels of 8 (or 16) bytes are 2536 (5072) bytes a row,
/// which the copy pads to 2560 (5120).
const W: u32 = 317;
const H: u32 = 123;

fn gpu(test: &str) -> Option<Gpu> {
    Gpu::start_for_test(test, &GpuOptions::default())
}

/// Largest allowed |GPU - CPU| for a value `v` in `format`.
///
/// Rgba32Float: the shader does the CPU's f32 operations, but Vulkan allows
/// a division 2.5 ulp, so 1e-5 relative (about 80 ulp) is ample and still
/// 200 times finer than one column's step in red (3e-3 at 317 pixels).
/// Rgba16Float: 11 significant bits. Rounding to nearest would err by half
/// an ulp, but Vulkan leaves the rounding of f32 to f16 writes to the
/// implementation and lavapipe truncates, so allow one ulp: at most 2^-10 of
/// the value, plus the f32 error above before the conversion.
fn tolerance(v: f32, format: FrameFormat) -> f32 {
    match format {
        FrameFormat::Rgba32Float => 1e-5 * v.abs().max(1.0),
        FrameFormat::Rgba16Float => v.abs() * 2f32.powi(-10) + 1e-5,
    }
}

/// Compares `actual` with the CPU pattern pixel by pixel: the worst error as
/// a fraction of the tolerance, or a message naming the first bad pixels.
fn compare(actual: &Image, expected: &Image, format: FrameFormat) -> Result<f32, String> {
    if (actual.width, actual.height) != (expected.width, expected.height) {
        return Err(format!("size {}x{}", actual.width, actual.height));
    }
    let mut bad = Vec::new();
    let mut worst = 0f32;
    for row in 0..expected.height {
        for x in 0..expected.width {
            let (a, e) = (actual.get(x, row), expected.get(x, row));
            for c in 0..3 {
                let d = (a[c] - e[c]).abs();
                worst = worst.max(d / tolerance(e[c], format));
                // Written so that a NaN fails.
                let within = d <= tolerance(e[c], format);
                if !within && bad.len() < 5 {
                    bad.push(format!("({x}, {row}) channel {c}: GPU {} CPU {}", a[c], e[c]));
                }
            }
        }
    }
    if bad.is_empty() { Ok(worst) } else { Err(format!("pixels differ: {}", bad.join("; "))) }
}

/// [`compare`], and on failure writes the image for inspection and panics.
fn check(actual: &Image, expected: &Image, format: FrameFormat, tag: &str) -> f32 {
    compare(actual, expected, format).unwrap_or_else(|e| {
        let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("gpu_device/{tag}.exr"));
        let _ = write_exr(&path, actual);
        panic!("{tag}: {e} (the GPU's image is in {})", path.display())
    })
}

#[test]
fn device_starts_and_reports_its_adapter() {
    let Some(gpu) = gpu("device_starts_and_reports_its_adapter") else { return };
    let info = gpu.adapter_info().clone();
    println!(
        "adapter {:?}, backend {:?}, type {:?}, driver {:?} {:?}; started in {:.1} ms",
        info.name,
        info.backend,
        info.device_type,
        info.driver,
        info.driver_info,
        gpu.start_time().as_secs_f64() * 1e3
    );
    assert!(!info.name.is_empty());
    let (name, max_2d) = gpu.run(|ctx| (ctx.info.name.clone(), ctx.device.limits().max_texture_dimension_2d)).unwrap();
    assert_eq!(name, info.name);
    assert!(max_2d >= 8192, "max 2D texture side {max_2d}");
}

#[test]
fn odd_size_render_matches_the_cpu_pattern() {
    let Some(gpu) = gpu("odd_size_render_matches_the_cpu_pattern") else { return };
    let expected = pattern_image(W, H);
    for format in [FrameFormat::Rgba16Float, FrameFormat::Rgba32Float] {
        let (image, _) = gpu
            .run(move |ctx| render_test_pattern(&ctx.device, &ctx.queue, PatternPass::Render, W, H, format))
            .unwrap()
            .unwrap();
        let worst = check(&image, &expected, format, &format!("render_{format:?}"));
        println!("render {format:?} {W}x{H}: worst error {worst:.3} of the tolerance");
        // The comparison can fail: the pattern of a one-pixel-wider image is
        // off by more than the tolerance everywhere but the first columns.
        assert!(compare(&image, &pattern_image(W + 1, H), format).is_err());
    }
}

#[test]
fn odd_size_compute_matches_the_cpu_pattern() {
    let Some(gpu) = gpu("odd_size_compute_matches_the_cpu_pattern") else { return };
    let format = FrameFormat::Rgba16Float;
    let (image, _) = gpu
        .run(move |ctx| render_test_pattern(&ctx.device, &ctx.queue, PatternPass::Compute, W, H, format))
        .unwrap()
        .unwrap();
    let worst = check(&image, &pattern_image(W, H), format, "compute_Rgba16Float");
    println!("compute {format:?} {W}x{H}: worst error {worst:.3} of the tolerance");
    // The compute pass writes Rgba16Float only and says so.
    let err = gpu
        .run(|ctx| render_test_pattern(&ctx.device, &ctx.queue, PatternPass::Compute, 8, 8, FrameFormat::Rgba32Float))
        .unwrap()
        .unwrap_err();
    assert!(err.to_string().contains("cannot write"), "{err}");
}

#[test]
fn a_read_back_frame_writes_as_exr_and_png() {
    let Some(gpu) = gpu("a_read_back_frame_writes_as_exr_and_png") else { return };
    let (image, _) = gpu
        .run(|ctx| render_test_pattern(&ctx.device, &ctx.queue, PatternPass::Render, W, H, FrameFormat::Rgba32Float))
        .unwrap()
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let exr = dir.path().join("frame.exr");
    write_exr(&exr, &image).unwrap();
    assert_eq!(read_exr(&exr).unwrap(), image);
    write_png(&dir.path().join("frame.png"), &image, 0.0).unwrap();
}

#[test]
fn many_jobs_from_several_threads_all_return() {
    let Some(gpu) = gpu("many_jobs_from_several_threads_all_return") else { return };
    let (threads, per_thread) = (6u32, 40u32);
    std::thread::scope(|s| {
        for t in 0..threads {
            let gpu = &gpu;
            s.spawn(move || {
                let handles: Vec<_> = (0..per_thread)
                    .map(|i| {
                        gpu.submit(move |ctx| {
                            // Real GPU work in every fourth job: a small frame drawn and read back.
                            if i % 4 == 0 {
                                let (image, _) = render_test_pattern(
                                    &ctx.device,
                                    &ctx.queue,
                                    PatternPass::Compute,
                                    3 + i,
                                    2 + t,
                                    FrameFormat::Rgba16Float,
                                )
                                .unwrap();
                                assert_eq!((image.width, image.height), (3 + i as usize, 2 + t as usize));
                            }
                            (t, i, std::thread::current().name().map(str::to_owned))
                        })
                        .unwrap()
                    })
                    .collect();
                for (i, h) in handles.into_iter().enumerate() {
                    assert_eq!(h.wait().unwrap(), (t, i as u32, Some("srtf-gpu".to_owned())));
                }
            });
        }
    });
    assert_eq!(gpu.queued(), 0);
}

#[test]
fn a_full_queue_reports_busy_instead_of_blocking() {
    let options = GpuOptions { queue_capacity: 2 };
    let Some(gpu) = Gpu::start_for_test("a_full_queue_reports_busy_instead_of_blocking", &options) else { return };
    // Occupy the device thread until released.
    let (started_tx, started_rx) = mpsc::channel();
    let (release_tx, release_rx) = mpsc::channel::<()>();
    let blocker = gpu
        .submit(move |_| {
            started_tx.send(()).unwrap();
            release_rx.recv().unwrap();
            "blocker"
        })
        .unwrap();
    started_rx.recv_timeout(Duration::from_secs(30)).unwrap();
    let queued: Vec<_> = (0..2).map(|i| gpu.try_submit(move |_| i).unwrap()).collect();
    assert_eq!(gpu.queued(), 2);
    let started = Instant::now();
    let err = gpu.try_submit(|_| 99).unwrap_err();
    assert!(matches!(err, GpuError::Busy { capacity: 2 }), "{err}");
    let (reply_tx, reply_rx) = mpsc::channel();
    let err = gpu.try_submit_with(|_| 98, move |r| reply_tx.send(r.unwrap()).unwrap()).unwrap_err();
    assert!(matches!(err, GpuError::Busy { .. }));
    assert!(started.elapsed() < Duration::from_secs(1), "try_submit blocked");
    assert!(reply_rx.recv().is_err(), "a refused job's reply is dropped uncalled");
    release_tx.send(()).unwrap();
    assert_eq!(blocker.wait().unwrap(), "blocker");
    assert_eq!(queued.into_iter().map(|h| h.wait().unwrap()).collect::<Vec<_>>(), [0, 1]);
    // Room again: the callback form delivers its result.
    let (reply_tx, reply_rx) = mpsc::channel();
    gpu.try_submit_with(|_| 7, move |r| reply_tx.send(r.unwrap()).unwrap()).unwrap();
    assert_eq!(reply_rx.recv_timeout(Duration::from_secs(30)).unwrap(), 7);
}

#[test]
fn a_panicking_job_is_reported_and_the_thread_goes_on() {
    let Some(gpu) = gpu("a_panicking_job_is_reported_and_the_thread_goes_on") else { return };
    let err = gpu.run(|_| -> u32 { panic!("deliberate") }).unwrap_err();
    assert!(matches!(&err, GpuError::JobPanicked(m) if m.contains("deliberate")), "{err}");
    assert_eq!(gpu.run(|_| 5).unwrap(), 5);
}

/// Median of `samples`.
fn median(mut samples: Vec<Duration>) -> Duration {
    samples.sort();
    samples[samples.len() / 2]
}

/// The benchmark baseline: a 512 x 512 test-pattern frame, split into render
/// and readback, reusing the pipelines, target and staging buffer as a
/// resident renderer would. Prints the medians; asserts only correctness.
#[test]
fn frame_512_timings() {
    let Some(gpu) = gpu("frame_512_timings") else { return };
    let (size, frames) = (512u32, 15usize);
    for (pass, format) in [
        (PatternPass::Render, FrameFormat::Rgba16Float),
        (PatternPass::Render, FrameFormat::Rgba32Float),
        (PatternPass::Compute, FrameFormat::Rgba16Float),
    ] {
        let (last, render, readback, served) = gpu
            .run(move |ctx| {
                let (device, queue) = (&ctx.device, &ctx.queue);
                let pattern = TestPattern::new(device).unwrap();
                let target = create_target(device, size, size, format, wgpu::TextureUsages::empty()).unwrap();
                let readback = Readback::new(device, size, size, format).unwrap();
                let (mut render, mut read, mut served) = (Vec::new(), Vec::new(), Vec::new());
                let mut last = None;
                for i in 0..frames + 2 {
                    let start = Instant::now();
                    let (image, times) = pattern.draw(device, queue, pass, &target, &readback).unwrap();
                    // The first two frames warm up (pipeline compilation, first allocation).
                    if i >= 2 {
                        served.push(start.elapsed());
                        render.push(times.render);
                        read.push(times.readback);
                    }
                    last = Some(image);
                }
                (last.unwrap(), median(render), median(read), median(served))
            })
            .unwrap();
        check(&last, &pattern_image(size, size), format, &format!("timing_{pass:?}_{format:?}"));
        println!(
            "{size}x{size} {pass:?} {format:?} on {}: render {:.2} ms, readback {:.2} ms, frame {:.2} ms (medians of {frames})",
            gpu.adapter_info().name,
            render.as_secs_f64() * 1e3,
            readback.as_secs_f64() * 1e3,
            served.as_secs_f64() * 1e3,
        );
    }
    // A job's round trip through the channel, on an idle device.
    let trips: Vec<_> = (0..50)
        .map(|_| {
            let start = Instant::now();
            gpu.run(|_| ()).unwrap();
            start.elapsed()
        })
        .collect();
    println!("job round trip: {:.1} us (median of 50)", median(trips).as_secs_f64() * 1e6);
}

/// An adapter that cannot run the renderer is refused with a message that
/// says what it lacks and what to install, not a panic: OpenGL (Mesa's EGL
/// on these machines, which is what `Gpu` falls back to without a Vulkan
/// driver) cannot render to the visibility pass's `Rgba32Float` target
/// (the frame it clears).
#[test]
fn an_adapter_that_cannot_run_the_renderer_is_refused_with_a_message() {
    let backends = wgpu::Backends::GL;
    let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
        backends,
        ..wgpu::InstanceDescriptor::new_without_display_handle_from_env()
    });
    let Some(adapter) = pollster::block_on(instance.enumerate_adapters(backends)).into_iter().next() else {
        assert_ne!(
            std::env::var("CI").as_deref(),
            Ok("true"),
            "no OpenGL adapter under CI=true (Mesa's EGL, libegl-mesa0, provides one)"
        );
        eprintln!("NOT RUN: an_adapter_that_cannot_run_the_renderer_is_refused_with_a_message: no OpenGL adapter");
        return;
    };
    let (device, _queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor::default())).unwrap();
    let err = match srtf::render::gpu::Renderer::new(&device) {
        Ok(_) => panic!("{:?} built the renderer: pick an adapter that cannot", adapter.get_info()),
        Err(e) => e,
    };
    let message = err.to_string();
    assert!(matches!(err, srtf::render::RenderError::Unsupported(_)), "{err:?}");
    assert!(message.contains("Rgba32Float"), "names what failed: {message}");
    assert!(message.contains("mesa-vulkan-drivers"), "says what to install: {message}");
}
