//! Python interoperability: `safetensors.numpy` loads `model.safetensors` as written, with the
//! same names, shapes and values. Skipped (with the reason printed) when python3, numpy or
//! safetensors is missing; `.ci/run` installs them.

use std::process::Command;

use joyra_checkpoint::{ManifestFields, Store, TensorRef, MODEL_FILE};

#[test]
fn python_safetensors_loads_model_file_as_is() {
    let probe = Command::new("python3")
        .args(["-c", "import numpy, safetensors.numpy"])
        .output();
    match probe {
        Ok(o) if o.status.success() => {}
        Ok(o) => {
            eprintln!(
                "SKIPPED: python3 lacks numpy/safetensors: {}",
                String::from_utf8_lossy(&o.stderr).trim()
            );
            return;
        }
        Err(e) => {
            eprintln!("SKIPPED: python3 not runnable: {e}");
            return;
        }
    }
    let t = tempfile::tempdir().unwrap();
    let store = Store::open(t.path()).unwrap();
    let a: Vec<f32> = (0..24).map(|i| i as f32 * 0.5 - 3.0).collect();
    let b: Vec<f32> = vec![f32::MIN_POSITIVE, -0.0, 1e30, 7.25, -1.5];
    let c: Vec<f32> = vec![42.0];
    let model = [
        TensorRef {
            name: "vision.patch_embed.w",
            shape: &[2, 3, 4],
            data: &a,
        },
        TensorRef {
            name: "blocks.0.norm.g",
            shape: &[5],
            data: &b,
        },
        TensorRef {
            name: "action_head.scale",
            shape: &[],
            data: &c,
        },
    ];
    store
        .commit("s1-000001", &model, &[], &ManifestFields::default(), &[])
        .unwrap();
    let path = store.dir("s1-000001").join(MODEL_FILE);
    let script = r#"
import sys, json, numpy as np, safetensors.numpy as s
d = s.load_file(sys.argv[1])
print(json.dumps({k: {"shape": list(v.shape), "dtype": str(v.dtype), "values": [float(x) for x in v.ravel()]} for k, v in d.items()}))
"#;
    let out = Command::new("python3")
        .args(["-c", script])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "python failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for t in &model {
        let g = &got[t.name];
        assert_eq!(g["dtype"], "float32", "{}", t.name);
        assert_eq!(g["shape"], serde_json::json!(t.shape), "{}", t.name);
        let vals: Vec<f32> = g["values"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap() as f32)
            .collect();
        assert_eq!(vals.len(), t.data.len());
        for (x, y) in vals.iter().zip(t.data) {
            assert_eq!(x.to_bits(), y.to_bits(), "{}", t.name);
        }
    }
    assert_eq!(got.as_object().unwrap().len(), 3);
}
