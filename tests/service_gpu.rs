//! Frames from the service's GPU renderer against the CPU twin
//! (`srtf::render::cpu::render`) of the same compressed material, object
//! and parameters, in both lighting modes; the residency budget (LRU
//! eviction and re-upload) and the 503 of a full GPU queue.
//!
//! The comparison is over the pixels both renderers cover, leaving out the
//! pixels the CPU twin flags ambiguous (within 1e-3 texel of a texel edge,
//! where f32 and f64 may pick different texels) and the silhouette (covered
//! pixels with a background neighbour: at a grazing view the triangle under
//! a pixel centre may differ, and the service's frame carries no triangle
//! ids to leave those out as `tests/render_gpu.rs` does). Pixels covered by
//! one renderer only are counted and must stay under 2 % of the covered
//! pixels. The tolerance, relative RMS <= 1e-3, is the issue's; measured on
//! llvmpipe: 7e-5 (local) and 1e-5 (environment).

mod service_common;

use std::time::Duration;

use glam::DVec3;
use serde_json::json;
use service_common::*;
use srtf::envmap::{EnvSettings, SkyPatch, WindowSpec, synthetic_sky};
use srtf::image_io::Image;
use srtf::reference::DirectionalLight;
use srtf::reference::mesh::MeshCamera;
use srtf::render::{FrameParams, Mode, cpu};
use srtf::service::store::AssetKind;

/// A sky: a bright warm patch and a blue gradient, equirectangular.
fn sky() -> Image {
    synthetic_sky(48, 24, SkyPatch { theta: 0.7, phi: 1.2, half_theta: 0.35, half_phi: 0.5, radiance: 5.0 })
}

struct Compared {
    rel_rms: f64,
    compared: usize,
    covered: usize,
    mismatched: usize,
    mean: f64,
}

/// Pixels on the CPU frame's silhouette: covered, with a background
/// 4-neighbour. There the view is grazing and the triangle a pixel centre
/// falls on may differ between f32 and f64 (the service's frame carries no
/// triangle ids to exclude those as `tests/render_gpu.rs` does).
fn silhouette(cpu: &cpu::CpuFrame) -> Vec<bool> {
    let (w, h) = (cpu.image.width as i64, cpu.image.height as i64);
    let t = &cpu.triangle;
    (0..t.len())
        .map(|p| {
            let (x, y) = (p as i64 % w, p as i64 / w);
            t[p] != 0
                && [(1, 0), (-1, 0), (0, 1), (0, -1)].iter().any(|(dx, dy)| {
                    let (nx, ny) = (x + dx, y + dy);
                    nx < 0 || ny < 0 || nx >= w || ny >= h || t[(ny * w + nx) as usize] == 0
                })
        })
        .collect()
}

fn compare(gpu: &Image, cpu: &cpu::CpuFrame, seam: &[bool]) -> Compared {
    assert_eq!((gpu.width, gpu.height), (cpu.image.width, cpu.image.height));
    let (mut num, mut den, mut sum) = (0.0, 0.0, 0.0);
    let (mut compared, mut covered, mut mismatched) = (0, 0, 0);
    let mut worst = (0.0f64, 0usize);
    let mut edge = 0;
    for p in 0..gpu.data.len() {
        let g = gpu.data[p];
        let c = cpu.image.data[p];
        assert!(g.iter().all(|v| v.is_finite() && *v >= 0.0), "pixel {p}: {g:?}");
        let g_on = g.iter().any(|v| *v > 0.0);
        let c_on = cpu.triangle[p] != 0;
        if c_on || g_on {
            covered += 1;
        }
        // Background on one side only: a silhouette pixel (or a dark one on the CPU).
        if (!c_on && g_on) || (c_on && !g_on && c.iter().any(|v| *v > 0.0)) {
            mismatched += 1;
            continue;
        }
        if seam[p] {
            edge += 1;
        }
        if !c_on || cpu.ambiguous[p] || seam[p] {
            continue;
        }
        compared += 1;
        let e: f64 = (0..3).map(|k| (g[k] as f64 - c[k] as f64).powi(2)).sum();
        if e > worst.0 {
            worst = (e, p);
        }
        for k in 0..3 {
            num += (g[k] as f64 - c[k] as f64).powi(2);
            den += (c[k] as f64).powi(2);
            sum += c[k] as f64;
        }
    }
    let (x, y) = (worst.1 % gpu.width, worst.1 / gpu.width);
    eprintln!("{edge} silhouette pixels left out; worst pixel ({x}, {y}): squared error {:.3e}", worst.0);
    Compared { rel_rms: (num / den).sqrt(), compared, covered, mismatched, mean: sum / (3 * compared.max(1)) as f64 }
}

fn compared(
    object: &srtf::object::ObjectAsset,
    material: &srtf::compress::Compressed,
    p: &FrameParams,
    img: &Image,
) -> Compared {
    let c = cpu::render(object, material, p).unwrap();
    compare(img, &c, &silhouette(&c))
}

fn check(name: &str, c: &Compared) {
    eprintln!(
        "{name}: rel RMS {:.3e} over {} pixels (mean {:.4}); {} of {} covered pixels disagree on coverage",
        c.rel_rms, c.compared, c.mean, c.mismatched, c.covered
    );
    assert!(c.compared > 2000, "{name}: too few pixels compared ({})", c.compared);
    assert!(c.mean > 1e-3, "{name}: the frame is (nearly) black: mean {}", c.mean);
    assert!(c.rel_rms <= 1e-3, "{name}: service frame vs CPU twin relative RMS {} > 1e-3", c.rel_rms);
    assert!((c.mismatched as f64) < 0.02 * c.covered as f64, "{name}: {} coverage mismatches", c.mismatched);
}

async fn exr(srv: &Server, path: &str) -> Image {
    let r = srv.http.get(srv.url(path)).header("accept", "image/x-exr").send().await.unwrap();
    let st = r.status();
    let b = r.bytes().await.unwrap();
    assert_eq!(st, 200, "{path}: {}", String::from_utf8_lossy(&b));
    srtf::envmap::decode(&b, None).unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gpu_frames_match_the_cpu_twin_in_both_modes() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    if !on_gpu(&srv, "gpu_frames_match_the_cpu_twin_in_both_modes").await {
        return;
    }
    let (obj, _, cmp) = tiny_object(&srv, icosphere_obj(4.0, 3)).await;
    let store = srv.service.state.store.clone();
    let (object, _) = srtf::object::ObjectAsset::decode(&store.read(AssetKind::Object, &obj).unwrap()).unwrap();
    let (material, _) = srtf::compress::Compressed::decode(&store.read(AssetKind::Compressed, &cmp).unwrap()).unwrap();
    let (centre, _) = srtf::render::bounds(&object.mesh);

    // 1. Local, one light, framed from +Z (azimuth 0, elevation 0), no shadows.
    let img = exr(
        &srv,
        &format!("/v1/objects/{obj}/frame?width=128&height=112&azimuth=0&elevation=0&light=0.3,0.8,0.5,2&shadows=0"),
    )
    .await;
    let mut p = FrameParams::local(
        srtf::render::framing_camera(&object.mesh, DVec3::Z, DVec3::Y),
        128,
        112,
        DirectionalLight { direction: DVec3::new(0.3, 0.8, 0.5).normalize(), irradiance: [2.0; 3] },
    );
    p.shadows = false;
    check("local, framed", &compared(&object, &material, &p, &img));

    // 2. Local, two coloured lights, azimuth 90, elevation 30, a given view height.
    let q = "width=140&height=120&azimuth=90&elevation=30&view_height=10&light=1,1,0,1,0.5,0.2&light=-0.2,0.5,1,0.3,0.4,0.9&shadows=0";
    let img = exr(&srv, &format!("/v1/objects/{obj}/frame?{q}")).await;
    let el = 30f64.to_radians();
    p.camera = MeshCamera::Orthographic {
        centre,
        towards_camera: DVec3::new(el.cos(), el.sin(), 0.0),
        up: DVec3::Y,
        view_height: 10.0,
    };
    (p.width, p.height) = (140, 120);
    p.lights = vec![
        DirectionalLight { direction: DVec3::new(1.0, 1.0, 0.0).normalize(), irradiance: [1.0, 0.5, 0.2] },
        DirectionalLight { direction: DVec3::new(-0.2, 0.5, 1.0).normalize(), irradiance: [0.3, 0.4, 0.9] },
    ];
    check("local, two lights", &compared(&object, &material, &p, &img));

    // 3. Environment: an uploaded sky, yaw 40, projected with the object's transfer bands.
    let sky = sky();
    let env = upload_environment(&srv, "sky", &sky).await;
    let q = format!("width=128&height=112&azimuth=0&elevation=0&mode=environment&environment={env}&yaw=40");
    let img = exr(&srv, &format!("/v1/objects/{obj}/frame?{q}")).await;
    let settings = EnvSettings { bands: object.transfer_bands(), window: WindowSpec::Sinc4, yaw_deg: 40.0 };
    p.camera = srtf::render::framing_camera(&object.mesh, DVec3::Z, DVec3::Y);
    (p.width, p.height) = (128, 112);
    p.mode = Mode::Environment;
    p.lights.clear();
    p.environment = Some(srtf::envmap::project(&sky, &settings).unwrap());
    check("environment, yaw 40", &compared(&object, &material, &p, &img));
    // Another yaw is another projection (cached per settings) and another frame.
    let other = exr(&srv, &format!("/v1/objects/{obj}/frame?{}", q.replace("yaw=40", "yaw=160"))).await;
    assert_ne!(other.data, img.data, "the yaw turns the environment");
    assert_eq!(srv.service.state.environments.projections(), 2);
    let _ = exr(&srv, &format!("/v1/objects/{obj}/frame?{q}&exposure=1")).await;
    assert_eq!(srv.service.state.environments.projections(), 2, "the projection is cached");

    // Five frames of one object: one upload each, nothing evicted, the bytes resident.
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await, Some(1.0));
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"material\"}").await, Some(1.0));
    assert_eq!(metric(&srv, "srtf_gpu_evictions_total").await, Some(0.0));
    let resident = metric(&srv, "srtf_gpu_resident_bytes").await.unwrap();
    assert!(resident > 1000.0, "resident bytes {resident}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn residency_budget_evicts_least_recently_used_and_reuploads() {
    let dir = tempfile::tempdir().unwrap();
    // One byte: every frame evicts all but its own two assets.
    let srv = Server::start(dir.path(), |c| c.gpu_memory_bytes = 1).await;
    if !on_gpu(&srv, "residency_budget_evicts_least_recently_used_and_reuploads").await {
        return;
    }
    let (a, _, cmp) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let (b, _, cmp_b) = tiny_object(&srv, icosphere_obj(3.0, 1)).await;
    assert_eq!(cmp, cmp_b, "one material");
    let q = "width=40&height=40&light=0,0,1,2";
    let get = |id: String| {
        let url = srv.url(&format!("/v1/objects/{id}/frame?{q}"));
        let http = srv.http.clone();
        async move {
            let r = http.get(url).send().await.unwrap();
            assert_eq!(r.status(), 200);
            r.bytes().await.unwrap()
        }
    };
    let a1 = get(a.clone()).await;
    let gpu = srv.service.state.renderer.resident_bytes();
    assert!(gpu > 0);
    let _ = get(b.clone()).await;
    let a2 = get(a.clone()).await;
    assert_eq!(a1, a2, "a re-uploaded object renders the same frame");
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await, Some(3.0), "A, B, then A again");
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"material\"}").await, Some(1.0), "the material stays");
    assert_eq!(metric(&srv, "srtf_gpu_evictions_total").await, Some(2.0));
    // Resident now: the material and A only.
    assert_eq!(metric(&srv, "srtf_gpu_resident_bytes").await, Some(gpu as f64));
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_gpu_queue_is_503_with_retry_after() {
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| {
        c.gpu_queue = 1;
        c.max_concurrent_renders = 64;
    })
    .await;
    if !on_gpu(&srv, "a_full_gpu_queue_is_503_with_retry_after").await {
        return;
    }
    let (obj, _, _) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let url = srv.url(&format!("/v1/objects/{obj}/frame?width=512&height=512"));
    assert_eq!(srv.http.get(&url).send().await.unwrap().status(), 200, "warm: decoded and resident");
    let mut tasks = Vec::new();
    for n in 0..32 {
        let (http, url) = (srv.http.clone(), format!("{url}&exposure={}", n as f64 * 0.1));
        tasks.push(tokio::spawn(async move {
            let r = http.get(url).send().await.unwrap();
            let st = r.status().as_u16();
            let retry = r.headers().get("retry-after").map(|v| v.to_str().unwrap().to_string());
            let body: serde_json::Value = if st == 200 { json!(null) } else { r.json().await.unwrap() };
            (st, retry, body)
        }));
    }
    let mut ok = 0;
    let mut busy = 0;
    for t in tasks {
        let (st, retry, body) = tokio::time::timeout(Duration::from_secs(60), t).await.unwrap().unwrap();
        match st {
            200 => ok += 1,
            503 => {
                busy += 1;
                assert_eq!(body["code"], "gpu_busy", "{body}");
                assert_eq!(retry.as_deref(), Some("1"));
            }
            _ => panic!("unexpected {st}: {body}"),
        }
    }
    eprintln!("{ok} frames, {busy} refused as busy");
    assert!(ok >= 1 && busy >= 1, "{ok} ok, {busy} busy");
    srv.stop().await;
}

/// Frames of stored object `obj` with compressed material `cmp`, decoded
/// once, as the frame endpoint hands them to the renderer: each call makes
/// one with its ticket; `params` frames the object's mesh.
fn preparer(
    srv: &Server,
    obj: &str,
    cmp: &str,
    params: fn(&srtf::mesh::Mesh) -> FrameParams,
) -> impl Fn(srtf::service::render::Ticket) -> srtf::service::render::Prepared + use<> {
    use std::sync::Arc;
    let store = &srv.service.state.store;
    let (object, _) = srtf::object::ObjectAsset::decode(&store.read(AssetKind::Object, obj).unwrap()).unwrap();
    let (material, _) = srtf::compress::Compressed::decode(&store.read(AssetKind::Compressed, cmp).unwrap()).unwrap();
    let params = params(&object.mesh);
    let (object, material) = (Arc::new(object), Arc::new(material));
    let (obj, cmp) = (obj.to_string(), cmp.to_string());
    move |ticket| srtf::service::render::Prepared {
        object_id: obj.clone(),
        material_id: cmp.clone(),
        object: object.clone(),
        material: material.clone(),
        params: params.clone(),
        ticket,
    }
}

/// A frame whose request went away before the renderer reached it (a
/// client that hung up, a request past its time limit) is skipped, not
/// rendered, and counted; a frame whose request still waits is rendered.
/// Deterministic: the first ticket's guard is dropped before submission.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_abandoned_frame_is_skipped_by_the_renderer() {
    use srtf::service::render::Ticket;
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |_| {}).await;
    if !on_gpu(&srv, "an_abandoned_frame_is_skipped_by_the_renderer").await {
        return;
    }
    let (obj, _, cmp) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let prepared = preparer(&srv, &obj, &cmp, |mesh| {
        FrameParams::local(
            srtf::render::framing_camera(mesh, DVec3::Z, DVec3::Y),
            64,
            64,
            DirectionalLight { direction: DVec3::Z, irradiance: [2.0; 3] },
        )
    });
    let metrics = srv.service.state.metrics.clone();
    let renderer = srv.service.state.renderer.clone();

    let gone = Ticket::new(Some(metrics.clone()));
    drop(gone.guard());
    let skipped = renderer.render(prepared(gone)).await;
    assert!(skipped.is_err(), "an abandoned frame is not rendered");
    assert_eq!(metric(&srv, "srtf_frames_abandoned_total").await, Some(1.0));
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await, None, "nothing was uploaded for it");

    let waiting = Ticket::new(Some(metrics));
    let _guard = waiting.guard();
    let frame = renderer.render(prepared(waiting)).await.expect("a waited-for frame renders");
    assert!(frame.image.data.iter().any(|p| p[0] > 0.0), "the frame is lit");
    assert_eq!(metric(&srv, "srtf_frames_abandoned_total").await, Some(1.0));
    srv.stop().await;
}

/// Two devices: a frame goes to the least busy one (the first on a tie),
/// so two frames submitted together render on both, each device uploads
/// the assets it renders once, the resident bytes are both copies, and
/// both devices give the same frame bit for bit (one driver, the same
/// pipelines). Deterministic: `render` marks its device busy before it
/// returns, so the second call picks the other device.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_devices_share_concurrent_frames_and_agree() {
    use srtf::service::render::Ticket;
    let dir = tempfile::tempdir().unwrap();
    let srv = Server::start(dir.path(), |c| c.gpu_devices = 2).await;
    if !on_gpu(&srv, "two_devices_share_concurrent_frames_and_agree").await {
        return;
    }
    let renderer = srv.service.state.renderer.clone();
    assert_eq!(renderer.parallelism(), 2);
    assert!(renderer.describe().ends_with(", 2 devices"), "{}", renderer.describe());
    let (obj, _, cmp) = tiny_object(&srv, icosphere_obj(4.0, 2)).await;
    let metrics = srv.service.state.metrics.clone();
    let make = preparer(&srv, &obj, &cmp, |mesh| {
        let mut p = FrameParams::local(
            srtf::render::framing_camera(mesh, DVec3::new(0.3, 0.5, 1.0), DVec3::Y),
            96,
            80,
            DirectionalLight { direction: DVec3::new(0.5, 0.8, 0.6), irradiance: [2.0; 3] },
        );
        p.shadows = true;
        p
    });
    let prepared = || make(Ticket::new(Some(metrics.clone())));
    // One frame alone: the first device.
    let alone = renderer.render(prepared()).await.expect("a frame renders");
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await, Some(1.0));
    let one_copy = renderer.resident_bytes();
    // Two at once: the first device is free again, so the first goes there
    // and the second to the other device, which uploads.
    let (a, b) = (renderer.render(prepared()), renderer.render(prepared()));
    let (a, b) = (a.await.expect("frame a"), b.await.expect("frame b"));
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"object\"}").await, Some(2.0), "one upload per device");
    assert_eq!(metric(&srv, "srtf_gpu_uploads_total{kind=\"material\"}").await, Some(2.0));
    assert_eq!(renderer.resident_bytes(), 2 * one_copy, "both copies are resident");
    assert_eq!(metric(&srv, "srtf_gpu_resident_bytes").await, Some(2.0 * one_copy as f64));
    assert!(alone.image.data.iter().any(|p| p[0] > 0.0), "the frame is lit");
    assert!(alone.image.data == a.image.data && a.image.data == b.image.data, "the devices agree bit for bit");
    srv.stop().await;
}
