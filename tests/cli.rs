//! The `overlapd` binary's project / describe / bench commands, run as a user runs them.

use crate::common;
use common::*;
use std::path::Path;

fn read_npy(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<f32>().unwrap())
}

#[test]
fn project_writes_the_reference_png8_images() {
    let dir = common::tempdir();
    let out = overlapd().args(["project", "--out"]).arg(dir.path()).args(FRAMES.map(scan_path)).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let g = golden();
    for f in FRAMES {
        let (shape, data) = read_npy(&dir.path().join(format!("{f}.npy")));
        assert_eq!(shape, vec![64, 900]);
        let want = &g[&format!("png8_max80.{f}")].1;
        assert!(data.iter().zip(want).filter(|(a, b)| a != b).count() <= 2, "{f}");
    }
    // raw ranges at 50 m, haomo32
    let out = overlapd()
        .args(["project", "--no-png8", "--max-range", "50", "--out"])
        .arg(dir.path().join("raw"))
        .arg(scan_path("000005"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let (_, data) = read_npy(&dir.path().join("raw").join("000005.npy"));
    assert!(data.iter().zip(&g["range_max50.000005"].1).filter(|(a, b)| a != b).count() <= 2);
    let out = overlapd()
        .args(["project", "--sensor", "haomo32", "--out"])
        .arg(dir.path().join("haomo"))
        .arg(scan_path("000000"))
        .output()
        .unwrap();
    assert!(out.status.success());
    let (shape, _) = read_npy(&dir.path().join("haomo").join("000000.npy"));
    assert_eq!(shape, vec![32, 900]);
}

#[test]
fn describe_matches_the_reference_in_argument_order() {
    let dir = common::tempdir();
    let g = golden();
    // the golden network inputs as .npy range images: exact parity, order 15, 0, 5
    let order = ["000015", "000000", "000005"];
    let mut paths = Vec::new();
    for f in order {
        let p = dir.path().join(format!("in_{f}.npy"));
        overlapd::scan::decode::write_npy_f32(&p, &[64, 900], &g[&format!("png8_max80.{f}")].1).unwrap();
        paths.push(p);
    }
    let ckpt = golden_dir().join("weights").join("kitti64_seed7.pth.tar");
    let out_path = dir.path().join("d.npy");
    let out = overlapd()
        .arg("describe")
        .arg("--weights")
        .arg(&ckpt)
        .arg("--out")
        .arg(&out_path)
        .args(&paths)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (shape, data) = read_npy(&out_path);
    assert_eq!(shape, vec![3, 256]);
    for (i, f) in order.iter().enumerate() {
        let want = &g[&format!("desc_kitti64_seed7.{f}")].1;
        let d = max_abs_diff(&data[i * 256..(i + 1) * 256], want);
        assert!(d <= 1e-5, "row {i} ({f}): {d:e}");
    }
    // straight from the .bin scans with random:7: each row is nearest its own frame's golden descriptor
    let out = overlapd()
        .args(["describe", "--weights", "random:7", "--out"])
        .arg(&out_path)
        .args(FRAMES.map(scan_path))
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("UNTRAINED"), "random weights are announced loudly: {stderr}");
    let (_, data) = read_npy(&out_path);
    for (i, f) in FRAMES.iter().enumerate() {
        let want = &g[&format!("desc_kitti64_seed7.{f}")].1;
        assert!(max_abs_diff(&data[i * 256..(i + 1) * 256], want) <= 1e-4, "{f}");
    }
}

#[test]
fn average_writes_the_mean_of_checkpoints_and_names_bad_ones() {
    let dir = common::tempdir();
    let g = golden();
    let ckpt = golden_dir().join("weights").join("kitti64_seed7.pth.tar");
    // the mean of a checkpoint with itself is that checkpoint: the golden descriptors again
    let mean = dir.path().join("avg").join("mean.safetensors");
    let out = overlapd().arg("average").arg("--out").arg(&mean).arg(&ckpt).arg(&ckpt).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("mean of 2 kitti64 checkpoints"));
    let img = dir.path().join("in.npy");
    overlapd::scan::decode::write_npy_f32(&img, &[64, 900], &g["png8_max80.000015"].1).unwrap();
    let desc = dir.path().join("d.npy");
    let out =
        overlapd().arg("describe").arg("--weights").arg(&mean).arg("--out").arg(&desc).arg(&img).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(max_abs_diff(&read_npy(&desc).1, &g["desc_kitti64_seed7.000015"].1) <= 1e-5);

    // one checkpoint alone, stored as f16 (the shipped model's type): half the bytes, and the
    // descriptor within f16's rounding of the weights
    let half = dir.path().join("half.safetensors");
    let out = overlapd().args(["average", "--dtype", "f16", "--out"]).arg(&half).arg(&ckpt).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("as f16"));
    let (full, small) = (std::fs::metadata(&mean).unwrap().len(), std::fs::metadata(&half).unwrap().len());
    assert!(small * 2 <= full + 4096, "{small} bytes against {full}");
    let out =
        overlapd().arg("describe").arg("--weights").arg(&half).arg("--out").arg(&desc).arg(&img).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let d = max_abs_diff(&read_npy(&desc).1, &g["desc_kitti64_seed7.000015"].1);
    assert!(d > 0.0 && d <= 2e-3, "f16 weights: {d}");

    let junk = dir.path().join("junk.safetensors");
    std::fs::write(&junk, b"not weights at all").unwrap();
    for (args, want) in [
        (vec![ckpt.clone(), junk.clone()], "junk.safetensors"),
        (vec![ckpt.clone(), "random:7".into()], "random:SEED"),
        (vec![ckpt.clone(), dir.path().join("nope.safetensors")], "nope.safetensors"),
    ] {
        let out =
            overlapd().arg("average").arg("--out").arg(dir.path().join("x.safetensors")).args(&args).output().unwrap();
        let e = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && e.contains(want), "{args:?}: {e}");
    }
}

#[test]
fn bench_json_has_the_documented_fields() {
    let out = overlapd().args(["bench", "--json", "--threads", "2", "--reps", "1"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["threads", "projection_ms", "inference_ms_b1", "inference_ms_b8", "model_resident_mb"] {
        assert!(v[k].as_f64().is_some_and(|x| x > 0.0), "{k} in {v}");
    }
    assert_eq!(v["threads"], 2);
    assert!(v["model_resident_mb"].as_f64().unwrap() <= 100.0);
}

#[test]
fn bad_inputs_fail_with_the_input_named() {
    let dir = common::tempdir();
    let bad = dir.path().join("broken.bin");
    std::fs::write(&bad, [0u8; 20]).unwrap();
    let empty = dir.path().join("empty.bin");
    std::fs::write(&empty, []).unwrap();
    let pcd = dir.path().join("bad.pcd");
    std::fs::write(&pcd, "VERSION 0.7\nFIELDS x y z\nSIZE 4 4\n").unwrap();
    let cases: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (vec!["project".into(), "--out".into(), dir.path().into(), bad.clone().into()], "not a multiple of 16"),
        (vec!["project".into(), "--out".into(), dir.path().into(), empty.clone().into()], "empty scan"),
        (vec!["project".into(), "--out".into(), dir.path().into(), pcd.clone().into()], "malformed PCD header"),
        (
            vec![
                "project".into(),
                "--sensor".into(),
                "lidar9".into(),
                "--out".into(),
                dir.path().into(),
                bad.clone().into(),
            ],
            "kitti64, haomo32 or a TOML file",
        ),
        (
            vec![
                "describe".into(),
                "--weights".into(),
                dir.path().join("nope.pth").into(),
                "--out".into(),
                dir.path().join("o.npy").into(),
                bad.clone().into(),
            ],
            "nope.pth",
        ),
        (
            vec![
                "describe".into(),
                "--weights".into(),
                "random:abc".into(),
                "--out".into(),
                dir.path().join("o.npy").into(),
                bad.clone().into(),
            ],
            "random:SEED",
        ),
    ];
    let ply = dir.path().join("cloud.ply");
    std::fs::write(&ply, "ply\nformat ascii 1.0\n").unwrap();
    let more: Vec<(Vec<std::ffi::OsString>, &str)> = vec![
        (vec!["project".into(), "--out".into(), dir.path().into(), ply.into()], "unsupported scan file extension .ply"),
        (
            vec!["project".into(), "--out".into(), dir.path().into(), dir.path().join("missing.bin").into()],
            "missing.bin: No such file or directory",
        ),
        (
            vec![
                "describe".into(),
                "--weights".into(),
                "random".into(),
                "--out".into(),
                dir.path().join("o.npy").into(),
                bad.clone().into(),
            ],
            "random:SEED (for example random:7)",
        ),
        // a negative number is an option's value, checked by the option's own rule
        (
            vec!["simulate".into(), "--out".into(), dir.path().join("sim").into(), "--step".into(), "-1".into()],
            "--step: must be a positive distance, got -1",
        ),
        (
            vec!["simulate".into(), "--out".into(), dir.path().join("sim").into(), "--frames".into(), "-3".into()],
            "invalid value '-3' for '--frames <FRAMES>'",
        ),
    ];
    for (args, want) in cases.into_iter().chain(more) {
        let out = overlapd().args(&args).output().unwrap();
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} should fail");
        assert!(stderr.contains(want), "{args:?}: {stderr}");
        assert!(stderr.matches("(os error").count() <= 1, "the OS error once: {stderr}");
        assert!(!stderr.contains("\u{1b}["), "no colour codes when stderr is not a terminal: {stderr}");
        if want.contains("16") || want.contains("empty") || want.contains("PCD") {
            assert!(stderr.contains(".bin") || stderr.contains(".pcd"), "names the file: {stderr}");
        }
    }
}

#[test]
fn custom_sensor_profile_from_toml() {
    let dir = common::tempdir();
    let prof = dir.path().join("vlp16.toml");
    std::fs::write(&prof, "name = \"vlp16\"\nbeams = 16\nwidth = 1800\nfov_up = 15.0\nfov_down = -15.0\n").unwrap();
    let out = overlapd()
        .arg("project")
        .arg("--sensor")
        .arg(&prof)
        .arg("--out")
        .arg(dir.path())
        .arg(scan_path("000000"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let (shape, _) = read_npy(&dir.path().join("000000.npy"));
    assert_eq!(shape, vec![16, 1800]);
}

#[test]
fn a_second_server_on_a_data_dir_names_the_process_holding_it() {
    let dir = common::tempdir();
    let data = dir.path().join("data");
    let s = common::server::Server::start(&data, &[]);
    let out = overlapd()
        .args(["serve", "--grpc-listen", "127.0.0.1:0", "--http-listen", "127.0.0.1:0", "--data-dir"])
        .arg(&data)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(stderr.contains(&format!("process {} (", s.child.id())) && stderr.contains("holds it"), "{stderr}");
    s.stop();
}

/// `describe` without `--weights` runs the shipped model and says so; `random:SEED` warns that it
/// is untrained; and a scan the server would refuse (fewer than 100 pixels in range) is refused
/// here too, by name.
#[test]
fn describe_defaults_to_the_shipped_model_and_refuses_an_empty_scan() {
    let dir = common::tempdir();
    let scan = common::scan_path("000000");
    let out = dir.path().join("d.npy");
    let shipped = overlapd().arg("describe").arg("--out").arg(&out).arg(&scan).output().unwrap();
    assert!(shipped.status.success(), "{}", String::from_utf8_lossy(&shipped.stderr));
    let said = String::from_utf8_lossy(&shipped.stdout);
    assert!(said.contains("model shipped:city-kitti64"), "{said}");
    let a = std::fs::read(&out).unwrap();
    let random = overlapd().args(["describe", "--weights", "random:7", "--out"]).arg(&out).arg(&scan).output().unwrap();
    assert!(random.status.success());
    assert!(String::from_utf8_lossy(&random.stderr).contains("UNTRAINED"), "random:SEED says so loudly");
    assert_ne!(a, std::fs::read(&out).unwrap(), "the shipped model is not random:7");
    // one point at the origin; every point beyond the range
    for (name, points) in [("origin.bin", vec![[0f32; 4]]), ("far.bin", vec![[500f32, 0.0, 0.0, 0.0]; 1000])] {
        let p = dir.path().join(name);
        std::fs::write(&p, points.iter().flatten().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()).unwrap();
        let o = overlapd().arg("describe").arg("--out").arg(&out).arg(&p).output().unwrap();
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && e.contains(name) && e.contains("no usable scan"), "{name}: {e}");
    }
    // the shipped model is kitti64's: another sensor needs its own weights
    let o = overlapd().args(["describe", "--sensor", "haomo32", "--out"]).arg(&out).arg(&scan).output().unwrap();
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && e.contains("shipped") && e.contains("--weights"), "{e}");
}
