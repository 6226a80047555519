//! Checkpoints: bit-exact round trips, PyTorch's byte layout, atomic writes, and a clear error
//! with an untouched store for every kind of bad file.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use midl_core::checkpoint::{load, load_tensors, load_tensors_into, save, save_tensors};
use midl_core::{Error, Float, Mat, MatRef, ParamStore};

/// A fresh directory under the system's temporary directory, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(test: &str) -> Self {
        let dir =
            std::env::temp_dir().join(format!("midl-checkpoint-{}-{test}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn file(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// A small model: an `[out, in]` weight, its `(1, out)` bias, a column, a scalar and an empty
/// matrix, with values that exercise every bit pattern class (NaN payloads, −0, ±∞,
/// subnormals).
fn model<T: Float>(seed: u32) -> ParamStore<T> {
    let special = [
        T::of(-0.0),
        T::infinity(),
        -T::infinity(),
        T::of(1e-310),
        T::of(1.5e-45),
    ];
    let value = |i: usize, j: usize, c: usize| {
        let k = i * 7 + j * 3 + c + seed as usize;
        if k.is_multiple_of(5) {
            special[k / 5 % special.len()]
        } else {
            T::of((k as f64).sin() * 10.0)
        }
    };
    let mut store = ParamStore::new();
    store.add(
        "encoder.0.weight",
        Mat::from_fn(3, 4, |i, j| value(i, j, 0)),
    );
    store.add("encoder.0.bias", Mat::from_fn(1, 3, |i, j| value(i, j, 1)));
    store.add("head.column", Mat::from_fn(4, 1, |i, j| value(i, j, 2)));
    store.add("log_alpha", Mat::from_fn(1, 1, |i, j| value(i, j, 3)));
    store.add("empty", Mat::zeros(0, 3));
    store
}

/// The same layout with every value zero.
fn zeros_like<T: Float>(store: &ParamStore<T>) -> ParamStore<T> {
    let mut out = ParamStore::new();
    for id in store.ids() {
        let v = store.value(id);
        out.add(store.name(id), Mat::zeros(v.nrows(), v.ncols()));
    }
    out
}

/// Every value of a store as raw bits, to compare stores exactly (NaN included).
fn bits<T: Float>(store: &ParamStore<T>) -> Vec<(String, Vec<u64>)> {
    store
        .ids()
        .map(|id| {
            let v = store.value(id);
            let mut b = Vec::new();
            for j in 0..v.ncols() {
                for i in 0..v.nrows() {
                    let mut bytes = Vec::new();
                    v[(i, j)].to_le_bytes_vec(&mut bytes);
                    bytes.resize(8, 0);
                    b.push(u64::from_le_bytes(bytes.try_into().unwrap()));
                }
            }
            (store.name(id).to_owned(), b)
        })
        .collect()
}

fn meta(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

/// The header of a safetensors file, parsed by hand: (header length, JSON).
fn header(bytes: &[u8]) -> (usize, serde_json::Value) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (n, serde_json::from_slice(&bytes[8..8 + n]).unwrap())
}

fn round_trip<T: Float>(test: &str) {
    let dir = TempDir::new(test);
    let path = dir.file("model.safetensors");
    let store = model::<T>(0);
    let m = meta(&[("step", "12000"), ("note", "quotes \" and unicode σ ∑")]);
    save(&store, &path, &m).unwrap();
    let mut loaded = zeros_like(&store);
    assert_eq!(load(&mut loaded, &path).unwrap(), m);
    assert_eq!(bits(&loaded), bits(&store));
    assert!(loaded.same_layout(&store));
}

#[test]
fn round_trip_is_bit_exact_in_f32() {
    round_trip::<f32>("rt32");
}

#[test]
fn round_trip_is_bit_exact_in_f64() {
    round_trip::<f64>("rt64");
}

#[test]
fn nan_payloads_survive() {
    let dir = TempDir::new("nan");
    let path = dir.file("m.safetensors");
    let mut store = ParamStore::<f32>::new();
    let payload = f32::from_bits(0x7fc0_1234);
    store.add(
        "x",
        Mat::from_fn(2, 2, |i, _| if i == 0 { payload } else { -payload }),
    );
    save(&store, &path, &BTreeMap::new()).unwrap();
    let mut loaded = zeros_like(&store);
    load(&mut loaded, &path).unwrap();
    assert_eq!(bits(&loaded), bits(&store));
}

#[test]
fn the_data_section_is_row_major_and_readable_as_pytorch_expects() {
    let dir = TempDir::new("layout");
    let path = dir.file("layer.safetensors");
    let mut store = ParamStore::<f32>::new();
    // weight[o, i] = 10 o + i: row-major order is 0, 1, 2, 10, 11, 12.
    store.add("fc.weight", Mat::from_fn(2, 3, |o, i| (10 * o + i) as f32));
    store.add("fc.bias", Mat::from_fn(1, 2, |_, o| -(o as f32) - 1.0));
    save(&store, &path, &BTreeMap::new()).unwrap();

    let bytes = fs::read(&path).unwrap();
    let (n, h) = header(&bytes);
    assert_eq!(n % 8, 0, "the header is padded to a multiple of 8 bytes");
    assert!(h.get("__metadata__").is_none(), "empty metadata is omitted");
    let w = &h["fc.weight"];
    assert_eq!(w["dtype"], "F32");
    assert_eq!(w["shape"], serde_json::json!([2, 3]));
    let b = &h["fc.bias"];
    assert_eq!(
        b["shape"],
        serde_json::json!([2]),
        "a (1, n) bias is a 1-D tensor, as in PyTorch"
    );

    let data = &bytes[8 + n..];
    let read = |info: &serde_json::Value| -> Vec<f32> {
        let (s, e) = (
            info["data_offsets"][0].as_u64().unwrap() as usize,
            info["data_offsets"][1].as_u64().unwrap() as usize,
        );
        data[s..e]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect()
    };
    assert_eq!(read(w), [0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
    assert_eq!(read(b), [-1.0, -2.0]);
    assert_eq!(data.len(), 8 * 4, "the body holds exactly the tensors");

    // The reference parser accepts the file as well.
    let parsed = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert_eq!(parsed.tensor("fc.weight").unwrap().shape(), [2, 3]);
}

#[test]
fn a_file_written_by_the_reference_writer_loads() {
    // What `safetensors.torch.save_file(nn.Linear(3, 2).state_dict())` writes: weight [2, 3]
    // row-major, bias [2]; and a [1, 2] tensor also fits a (1, 2) parameter.
    let dir = TempDir::new("reference");
    let path = dir.file("torch.safetensors");
    let w: Vec<u8> = [1.0f64, 2.0, 3.0, 4.0, 5.0, 6.0]
        .iter()
        .flat_map(|x| x.to_le_bytes())
        .collect();
    let b: Vec<u8> = [7.0f64, 8.0].iter().flat_map(|x| x.to_le_bytes()).collect();
    fn view(shape: Vec<usize>, data: &[u8]) -> safetensors::tensor::TensorView<'_> {
        safetensors::tensor::TensorView::new(safetensors::Dtype::F64, shape, data).unwrap()
    }
    let tensors = vec![
        ("fc.weight", view(vec![2, 3], &w)),
        ("fc.bias", view(vec![2], &b)),
        ("gain", view(vec![1, 2], &b)),
    ];
    let metadata = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
    fs::write(
        &path,
        safetensors::serialize(tensors, Some(metadata)).unwrap(),
    )
    .unwrap();

    let mut store = ParamStore::<f64>::new();
    let wid = store.add("fc.weight", Mat::zeros(2, 3));
    let bid = store.add("fc.bias", Mat::zeros(1, 2));
    let gid = store.add("gain", Mat::zeros(1, 2));
    assert_eq!(load(&mut store, &path).unwrap(), meta(&[("format", "pt")]));
    assert_eq!(store.value(wid)[(1, 0)], 4.0);
    assert_eq!(store.value(wid)[(0, 2)], 3.0);
    assert_eq!(store.value(bid)[(0, 1)], 8.0);
    assert_eq!(store.value(gid)[(0, 0)], 7.0);
}

#[test]
fn the_same_store_always_gives_the_same_bytes() {
    let dir = TempDir::new("determinism");
    let store = model::<f32>(1);
    let m = meta(&[("b", "2"), ("a", "1"), ("c", "3")]);
    save(&store, dir.file("one"), &m).unwrap();
    save(&store, dir.file("two"), &m).unwrap();
    assert_eq!(
        fs::read(dir.file("one")).unwrap(),
        fs::read(dir.file("two")).unwrap()
    );
}

#[test]
fn saving_leaves_no_temporary_file_and_replaces_the_old_file() {
    let dir = TempDir::new("atomic");
    let path = dir.file("ckpt.safetensors");
    save(&model::<f32>(0), &path, &meta(&[("step", "1")])).unwrap();
    save(&model::<f32>(3), &path, &meta(&[("step", "2")])).unwrap();
    let names: Vec<_> = fs::read_dir(&dir.0)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, ["ckpt.safetensors"], "only the checkpoint remains");
    let mut loaded = zeros_like(&model::<f32>(0));
    assert_eq!(load(&mut loaded, &path).unwrap(), meta(&[("step", "2")]));
    assert_eq!(bits(&loaded), bits(&model::<f32>(3)));
}

#[test]
fn saving_into_a_missing_directory_is_an_io_error() {
    let dir = TempDir::new("nodir");
    let path = dir.file("no/such/dir/ckpt.safetensors");
    let err = save(&model::<f32>(0), &path, &BTreeMap::new()).unwrap_err();
    assert!(matches!(err, Error::Io { .. }), "{err}");
    assert!(!path.exists());
}

/// Loads `path` into a copy of `store`, expects an error, and checks that the copy is unchanged.
fn load_fails<T: Float>(store: &ParamStore<T>, path: &Path) -> Error {
    let mut target = store.clone();
    let err = load(&mut target, path).unwrap_err();
    assert_eq!(
        bits(&target),
        bits(store),
        "a failed load changed the store ({err})"
    );
    err
}

/// A store that a saved `model(0)` would half-load into: same names, other values.
fn target() -> ParamStore<f32> {
    model::<f32>(2)
}

#[test]
fn a_missing_tensor_is_named() {
    let dir = TempDir::new("missing");
    let path = dir.file("m.safetensors");
    let (full, mut partial) = (model::<f32>(0), ParamStore::<f32>::new());
    for id in full.ids() {
        if full.name(id) != "head.column" {
            partial.add(full.name(id), full.value(id).clone());
        }
    }
    save(&partial, &path, &BTreeMap::new()).unwrap();
    let err = load_fails(&target(), &path);
    assert!(
        matches!(&err, Error::MissingTensor { name, .. } if name == "head.column"),
        "{err:?}"
    );
    assert!(err.to_string().contains("`head.column`"), "{err}");
}

#[test]
fn an_unexpected_tensor_is_named() {
    let dir = TempDir::new("unexpected");
    let path = dir.file("m.safetensors");
    let mut bigger = model::<f32>(0);
    bigger.add("stray.weight", Mat::zeros(2, 2));
    save(&bigger, &path, &BTreeMap::new()).unwrap();
    let err = load_fails(&target(), &path);
    assert!(
        matches!(&err, Error::UnexpectedTensor { name, .. } if name == "stray.weight"),
        "{err:?}"
    );
    assert!(err.to_string().contains("`stray.weight`"), "{err}");
}

#[test]
fn a_wrong_shape_is_named_with_both_shapes() {
    let dir = TempDir::new("shape");
    // The transposed weight: a [in, out] file where [out, in] is expected.
    let mut store = model::<f32>(0);
    let id = store.id("encoder.0.weight").unwrap();
    *store.value_mut(id) = Mat::zeros(4, 3);
    save(&store, dir.file("t.safetensors"), &BTreeMap::new()).unwrap();
    let err = load_fails(&target(), &dir.file("t.safetensors"));
    match &err {
        Error::ShapeMismatch {
            name,
            expected,
            found,
            ..
        } => {
            assert_eq!(
                (name.as_str(), &expected[..], &found[..]),
                ("encoder.0.weight", &[3, 4][..], &[4, 3][..])
            );
        }
        other => panic!("{other:?}"),
    }
    assert!(
        err.to_string().contains("`encoder.0.weight`") && err.to_string().contains("[4, 3]"),
        "{err}"
    );

    // A bias of the wrong length is reported in its 1-D file shape.
    let mut store = model::<f32>(0);
    let id = store.id("encoder.0.bias").unwrap();
    *store.value_mut(id) = Mat::zeros(1, 5);
    save(&store, dir.file("b.safetensors"), &BTreeMap::new()).unwrap();
    let err = load_fails(&target(), &dir.file("b.safetensors"));
    assert!(
        matches!(&err, Error::ShapeMismatch { name, expected, found, .. }
            if name == "encoder.0.bias" && expected == &[3] && found == &[5]),
        "{err:?}"
    );
}

#[test]
fn a_three_dimensional_tensor_does_not_fit_a_matrix() {
    let dir = TempDir::new("rank");
    let path = dir.file("r.safetensors");
    let data = vec![0u8; 8 * 4];
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, vec![2, 2, 2], &data)
        .unwrap();
    fs::write(&path, safetensors::serialize([("x", view)], None).unwrap()).unwrap();
    let mut store = ParamStore::<f32>::new();
    store.add("x", Mat::zeros(2, 4));
    let err = load_fails(&store, &path);
    assert!(
        matches!(&err, Error::ShapeMismatch { found, .. } if found == &[2, 2, 2]),
        "{err:?}"
    );
    let err = load_tensors::<f32>(&path).unwrap_err();
    assert!(
        matches!(&err, Error::CorruptCheckpoint { .. }) && err.to_string().contains("`x`"),
        "{err}"
    );
}

#[test]
fn a_wrong_dtype_is_named() {
    let dir = TempDir::new("dtype");
    let path = dir.file("d.safetensors");
    save(&model::<f64>(0), &path, &BTreeMap::new()).unwrap();
    let err = load_fails(&target(), &path);
    assert!(
        matches!(&err, Error::DtypeMismatch { expected, found, .. } if expected == "F32" && found == "F64"),
        "{err:?}"
    );
    assert!(
        err.to_string().contains("F64") && err.to_string().contains("F32"),
        "{err}"
    );
    assert!(matches!(
        load_tensors::<f32>(&path).unwrap_err(),
        Error::DtypeMismatch { .. }
    ));
}

#[test]
fn a_truncated_file_is_reported_as_such() {
    let dir = TempDir::new("truncated");
    let path = dir.file("full.safetensors");
    save(&model::<f32>(0), &path, &meta(&[("step", "5")])).unwrap();
    let bytes = fs::read(&path).unwrap();
    let (n, _) = header(&bytes);
    let cut = dir.file("cut.safetensors");
    let cases = [
        (bytes.len() - 1, "truncated body"),
        (bytes.len() - 4, "truncated body"),
        (8 + n + 3, "truncated body"),
        (8 + n, "truncated body"),
        (8 + n / 2, "truncated header"),
        (9, "truncated header"),
        (5, "truncated"),
        (0, "truncated"),
    ];
    for (len, says) in cases {
        fs::write(&cut, &bytes[..len]).unwrap();
        let err = load_fails(&target(), &cut);
        assert!(
            matches!(err, Error::CorruptCheckpoint { .. }),
            "{len} bytes: {err:?}"
        );
        assert!(
            err.to_string().contains(says),
            "{len} bytes: `{err}` should say `{says}`"
        );
    }
    // Bytes after the last tensor are corruption too, if not truncation.
    let mut longer = bytes.clone();
    longer.extend_from_slice(&[0; 4]);
    fs::write(&cut, &longer).unwrap();
    assert!(matches!(
        load_fails(&target(), &cut),
        Error::CorruptCheckpoint { .. }
    ));
}

#[test]
fn garbage_is_not_a_checkpoint() {
    let dir = TempDir::new("garbage");
    let path = dir.file("g.safetensors");
    let mut bad_json = 16u64.to_le_bytes().to_vec();
    bad_json.extend_from_slice(b"{not json at all");
    let mut huge = u64::MAX.to_le_bytes().to_vec();
    huge.extend_from_slice(b"{}");
    let mut bad_offsets = Vec::new();
    let h = br#"{"x":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#;
    bad_offsets.extend_from_slice(&(h.len() as u64).to_le_bytes());
    bad_offsets.extend_from_slice(h);
    bad_offsets.extend_from_slice(&[0; 4]);
    let files: [&[u8]; 4] = [
        b"this is a text file, not a safetensors checkpoint",
        &bad_json,
        &huge,
        &bad_offsets,
    ];
    for bytes in files {
        fs::write(&path, bytes).unwrap();
        let err = load_fails(&target(), &path);
        assert!(matches!(err, Error::CorruptCheckpoint { .. }), "{err:?}");
        assert!(err.to_string().contains("corrupt"), "{err}");
    }
}

#[test]
fn a_missing_file_is_an_io_error() {
    let dir = TempDir::new("nofile");
    let err = load_fails(&target(), &dir.file("absent.safetensors"));
    assert!(matches!(err, Error::Io { .. }), "{err:?}");
    assert!(err.to_string().contains("absent.safetensors"), "{err}");
}

#[test]
fn tensors_under_prefixes_round_trip_and_load_all_or_nothing() {
    // A model and an optimiser's moments in one file, under prefixes.
    let dir = TempDir::new("prefixes");
    let path = dir.file("resume.safetensors");
    let w = Mat::from_fn(2, 3, |i, j| (i * 3 + j) as f64);
    let m = Mat::from_fn(2, 3, |i, j| 0.1 * (i + j) as f64);
    let v = Mat::from_fn(1, 3, |_, j| 0.01 * j as f64);
    let tensors: [(&str, MatRef<'_, f64>); 3] = [
        ("model.w", w.as_ref()),
        ("adam.m.w", m.as_ref()),
        ("adam.v.b", v.as_ref()),
    ];
    save_tensors(&path, &tensors, &meta(&[("adam.step", "7")])).unwrap();

    let (all, md) = load_tensors::<f64>(&path).unwrap();
    assert_eq!(md, meta(&[("adam.step", "7")]));
    let names: Vec<_> = all.keys().map(String::as_str).collect();
    assert_eq!(names, ["adam.m.w", "adam.v.b", "model.w"]);
    assert_eq!(
        (&all["adam.m.w"], &all["adam.v.b"], &all["model.w"]),
        (&m, &v, &w)
    );

    let (mut a, mut b, mut c) = (Mat::zeros(2, 3), Mat::zeros(1, 3), Mat::zeros(2, 3));
    load_tensors_into(
        &path,
        &mut [
            ("adam.m.w", &mut a),
            ("adam.v.b", &mut b),
            ("model.w", &mut c),
        ],
    )
    .unwrap();
    assert_eq!((&a, &b, &c), (&m, &v, &w));

    // A target of the wrong shape: nothing is written, not even the targets that fit.
    let (mut a, mut b, mut c) = (Mat::<f64>::zeros(2, 3), Mat::zeros(1, 3), Mat::zeros(3, 2));
    let err = load_tensors_into(
        &path,
        &mut [
            ("adam.m.w", &mut a),
            ("adam.v.b", &mut b),
            ("model.w", &mut c),
        ],
    )
    .unwrap_err();
    assert!(
        matches!(&err, Error::ShapeMismatch { name, .. } if name == "model.w"),
        "{err:?}"
    );
    assert_eq!(
        (a, b, c),
        (Mat::zeros(2, 3), Mat::zeros(1, 3), Mat::zeros(3, 2))
    );
}

#[test]
#[should_panic(expected = "used twice")]
fn duplicate_names_are_a_programming_error() {
    let dir = TempDir::new("dup");
    let x = Mat::<f32>::zeros(1, 1);
    let _ = save_tensors(
        dir.file("d"),
        &[("a", x.as_ref()), ("a", x.as_ref())],
        &BTreeMap::new(),
    );
}
