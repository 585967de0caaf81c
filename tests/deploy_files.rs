//! The deployment files under `deploy/` stay runnable: the arguments of the
//! systemd unit's `ExecStart` and of the Dockerfile's `ENTRYPOINT` + `CMD`
//! are given to the real binary (with the listen address replaced by a
//! loopback port 0 and the data directory by a temporary one, and the demo
//! off), which must start, answer `/healthz` and `/readyz`, and exit 0 on
//! SIGTERM. A renamed or removed option fails here, not on a server.

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn deploy(name: &str) -> String {
    std::fs::read_to_string(format!("{}/deploy/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

/// The arguments after `serve`, with `--addr` and `--data` replaced.
fn localised(args: &[String], data: &std::path::Path) -> Vec<String> {
    let serve = args.iter().position(|a| a == "serve").expect("the command runs `srtf serve`");
    let mut out = Vec::new();
    let mut it = args[serve + 1..].iter();
    let mut seen = (false, false);
    while let Some(a) = it.next() {
        match a.as_str() {
            "--addr" => {
                it.next().expect("--addr has a value");
                out.extend(["--addr".into(), "127.0.0.1:0".into()]);
                seen.0 = true;
            }
            "--data" => {
                it.next().expect("--data has a value");
                out.extend(["--data".into(), data.display().to_string()]);
                seen.1 = true;
            }
            _ => out.push(a.clone()),
        }
    }
    assert!(seen.0 && seen.1, "the deployment names its address and data directory: {args:?}");
    assert!(!out.iter().any(|a| a == "127.0.0.1:8080"), "a deployment listens beyond loopback");
    out.push("--no-demo".into());
    out
}

async fn runs(what: &str, args: Vec<String>) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_srtf"))
        .arg("serve")
        .args(&args)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    let Some(addr) = line.split("http://").nth(1).and_then(|s| s.split_whitespace().next()) else {
        let out = child.wait_with_output().unwrap();
        panic!("{what}: srtf serve {args:?} did not start: {}", String::from_utf8_lossy(&out.stderr));
    };
    let base = format!("http://{addr}");
    let http = reqwest::Client::new();
    assert_eq!(http.get(format!("{base}/healthz")).send().await.unwrap().status(), 200, "{what}");
    let t0 = Instant::now();
    loop {
        let st = http.get(format!("{base}/readyz")).send().await.unwrap().status();
        if st == 200 {
            break;
        }
        assert!(t0.elapsed() < Duration::from_secs(30), "{what}: not ready in 30 s ({st})");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    Command::new("kill").args(["-TERM", &child.id().to_string()]).status().unwrap();
    let status = child.wait().unwrap();
    assert!(status.success(), "{what}: SIGTERM exits 0, got {status}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_systemd_unit_and_the_container_start_the_service() {
    let unit = deploy("srtf.service");
    let exec = unit.lines().find_map(|l| l.strip_prefix("ExecStart=")).expect("the unit has an ExecStart");
    let args: Vec<String> = exec.split_whitespace().map(str::to_string).collect();
    assert!(args[0].ends_with("/srtf"), "{exec}");
    assert!(unit.contains("KillSignal=SIGTERM") && unit.contains("StateDirectory=srtf"));
    let dir = tempfile::tempdir().unwrap();
    runs("systemd unit", localised(&args, dir.path())).await;

    // The Dockerfile's exec-form ENTRYPOINT and CMD, as JSON arrays.
    let docker = deploy("Dockerfile");
    let array = |key: &str| -> Vec<String> {
        let l = docker.lines().find_map(|l| l.strip_prefix(key)).unwrap_or_else(|| panic!("no {key}"));
        serde_json::from_str(l.trim()).unwrap_or_else(|e| panic!("{key} is not an exec-form array: {e}"))
    };
    let mut args = array("ENTRYPOINT ");
    args.extend(array("CMD "));
    assert!(args[0].ends_with("/srtf"), "{args:?}");
    assert!(docker.contains("mesa-vulkan-drivers"), "the image carries the software Vulkan driver");
    let dir = tempfile::tempdir().unwrap();
    runs("Dockerfile", localised(&args, dir.path())).await;
}
