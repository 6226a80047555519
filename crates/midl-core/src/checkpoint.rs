//! Checkpoints as safetensors files in PyTorch's layout, so that a user can load midl's
//! weights with `safetensors.torch.load_file` into a `torch.nn.Module` and the other way round.
//!
//! The layout rules:
//!
//! - **Names** are the [`ParamStore`]'s dotted names (`dynamics.0.layer1.weight`), which
//!   [`crate::nn`] chooses to match the equivalent PyTorch modules' state-dict keys.
//! - **Weights are `[out, in]`**, as `nn.Linear` stores them; a `ParamStore` keeps them in that
//!   shape already, so an `(r, c)` matrix is written as the 2-D tensor `[r, c]`.
//! - **Row vectors are 1-D**: every `(1, n)` matrix (biases, LayerNorm gains and shifts) is
//!   written as the 1-D tensor `[n]`, which is how PyTorch stores them. On loading, a 1-D `[n]`
//!   tensor, or a 2-D `[1, n]` one, fills a `(1, n)` parameter. No other reshaping happens.
//! - **Data are row-major** (C order, as safetensors and PyTorch require) and little-endian; faer
//!   keeps matrices column-major, so they are transposed on the way in and out.
//! - **The dtype** is the store's scalar (`F32` for `f32`, `F64` for `f64`); loading a file of
//!   another dtype is an error, never a silent conversion.
//! - **Metadata** is the safetensors `__metadata__` string map (step counters, config hash, ...),
//!   omitted from the header when empty. Tensors appear in the header and body in name order, so
//!   the same store and metadata always give the same bytes.
//!
//! Writing is atomic: the file goes to `<path>.tmp` in the same directory, is flushed to disk,
//! and is renamed over `path`, so a crash leaves either the old file or the new one. Reading is
//! transactional: everything is checked (names, dtypes, shapes, sizes) and decoded into
//! temporaries before the first parameter changes, so a failed load changes nothing.
//!
//! The lower-level [`save_tensors`], [`load_tensors`] and [`load_tensors_into`] work on named
//! matrices of any origin, for checkpoints that hold more than one store's parameters (an
//! optimiser's moments under a prefix, say).
//!
//! ```
//! use std::collections::BTreeMap;
//! use midl_core::{checkpoint, Mat, ParamStore};
//!
//! let dir = std::env::temp_dir().join(format!("midl-doc-{}", std::process::id()));
//! std::fs::create_dir_all(&dir).unwrap();
//! let path = dir.join("model.safetensors");
//!
//! let mut store = ParamStore::<f32>::new();
//! store.add("layer.weight", Mat::from_fn(2, 3, |i, j| (3 * i + j) as f32)); // [out, in]
//! store.add("layer.bias", Mat::from_fn(1, 2, |_, j| j as f32)); // saved as [2]
//! let meta = BTreeMap::from([("step".to_string(), "1000".to_string())]);
//! checkpoint::save(&store, &path, &meta).unwrap();
//!
//! let mut fresh = ParamStore::<f32>::new();
//! let w = fresh.add("layer.weight", Mat::zeros(2, 3));
//! fresh.add("layer.bias", Mat::zeros(1, 2));
//! assert_eq!(checkpoint::load(&mut fresh, &path).unwrap(), meta);
//! assert_eq!(fresh.value(w)[(1, 2)], 5.0);
//! # std::fs::remove_dir_all(&dir).unwrap();
//! ```

use std::collections::{BTreeMap, BTreeSet};
use std::fs::{self, File};
use std::io::Write;
use std::path::{Path, PathBuf};

use faer::{Mat, MatRef};
use safetensors::tensor::{Metadata as Header, TensorInfo};
use safetensors::{SafeTensorError, SafeTensors};

use crate::{Error, Float, ParamStore, Result};

/// A checkpoint's metadata: the safetensors `__metadata__` map of strings (step counters,
/// config hashes, anything a resume needs beyond tensors).
pub type Metadata = BTreeMap<String, String>;

/// Named matrices as [`load_tensors`] returns them, in name order.
pub type Tensors<T> = BTreeMap<String, Mat<T>>;

/// Bytes of the little-endian `u64` header length that opens every safetensors file.
const LEN_PREFIX: usize = 8;

/// The reserved header key of the metadata map.
const METADATA_KEY: &str = "__metadata__";

// -------------------------------------------------------------------- store level

/// Saves every parameter of `store` under its name, with `metadata`, atomically (see the
/// module docs for the layout: `[out, in]` weights, 1-D row vectors, row-major data).
///
/// Gradients are not saved.
///
/// # Errors
/// [`Error::Io`] if the temporary file cannot be written or renamed into place; `path` is then
/// unchanged and the temporary file removed.
pub fn save<T: Float>(
    store: &ParamStore<T>,
    path: impl AsRef<Path>,
    metadata: &Metadata,
) -> Result<()> {
    let tensors: Vec<(&str, MatRef<'_, T>)> = store
        .ids()
        .map(|id| (store.name(id), store.value(id).as_ref()))
        .collect();
    save_tensors(path, &tensors, metadata)
}

/// Loads every parameter of `store` from `path` and returns the file's metadata.
///
/// The file must hold exactly the store's names, each with the store's dtype and the shape of
/// its parameter (a 1-D `[n]` tensor fits a `(1, n)` parameter). Everything is checked and
/// decoded before the first value changes: on any error the store is left exactly as it was.
/// Gradients are left alone.
///
/// # Errors
/// - [`Error::Io`]: the file cannot be read.
/// - [`Error::CorruptCheckpoint`]: not a safetensors file, or truncated (the reason says where).
/// - [`Error::MissingTensor`]: a parameter of the store has no tensor in the file.
/// - [`Error::UnexpectedTensor`]: the file has a tensor the store does not.
/// - [`Error::DtypeMismatch`]: a tensor is not of the store's scalar type.
/// - [`Error::ShapeMismatch`]: a tensor does not fit its parameter's shape.
pub fn load<T: Float>(store: &mut ParamStore<T>, path: impl AsRef<Path>) -> Result<Metadata> {
    let path = path.as_ref();
    let expected: Vec<(&str, (usize, usize))> = store
        .ids()
        .map(|id| {
            let v = store.value(id);
            (store.name(id), (v.nrows(), v.ncols()))
        })
        .collect();
    let (values, metadata) = read_exact::<T>(path, &expected)?;
    let ids: Vec<_> = store.ids().collect();
    for (id, value) in ids.into_iter().zip(values) {
        *store.value_mut(id) = value;
    }
    Ok(metadata)
}

// -------------------------------------------------------------------- tensor level

/// Saves named matrices with `metadata`, atomically, in the layout of the module docs.
///
/// Used by [`save`]; call it directly to write tensors of several origins into one file (a
/// model's parameters and its optimiser's moments under distinct prefixes, say).
///
/// # Errors
/// [`Error::Io`] if the temporary file cannot be written or renamed into place; `path` is then
/// unchanged and the temporary file removed.
///
/// # Panics
/// If two tensors share a name, or a name is empty or the reserved `__metadata__`.
#[track_caller]
pub fn save_tensors<T: Float>(
    path: impl AsRef<Path>,
    tensors: &[(&str, MatRef<'_, T>)],
    metadata: &Metadata,
) -> Result<()> {
    let bytes = encode(tensors, metadata);
    write_atomically(path.as_ref(), &bytes)
}

/// Reads every tensor of a file as a matrix of `T`, by name, with the file's metadata.
///
/// For files whose contents the caller does not know in advance (inspection, conversion); a
/// 1-D `[n]` tensor becomes a `(1, n)` matrix and a 2-D `[r, c]` one an `(r, c)` matrix.
/// Nothing is returned unless every tensor decodes.
///
/// # Errors
/// [`Error::Io`] and [`Error::CorruptCheckpoint`] as in [`load`]; [`Error::DtypeMismatch`] if a
/// tensor is not of type `T`; [`Error::CorruptCheckpoint`] also for a tensor of another rank
/// than 1 or 2, which no matrix holds.
pub fn load_tensors<T: Float>(path: impl AsRef<Path>) -> Result<(Tensors<T>, Metadata)> {
    let path = path.as_ref();
    let file = read_file(path)?;
    let mut names: Vec<String> = file.header.tensors().into_keys().collect();
    names.sort();
    let mut out = Tensors::new();
    for name in names {
        let info = file.header.info(&name).expect("name taken from the header");
        check_dtype::<T>(path, &name, info)?;
        let shape = match info.shape[..] {
            [n] => (1, n),
            [r, c] => (r, c),
            _ => {
                return Err(Error::CorruptCheckpoint {
                    path: path.to_owned(),
                    reason: format!(
                        "tensor `{name}` has shape {:?}; only 1-D and 2-D tensors map to matrices",
                        info.shape
                    ),
                })
            }
        };
        let value = decode::<T>(file.tensor_bytes(info), shape);
        out.insert(name, value);
    }
    Ok((out, file.metadata()))
}

/// Loads a file into existing matrices, all or nothing, and returns the file's metadata.
///
/// `targets` names every matrix to fill; the file must hold exactly these names, each with dtype
/// `T` and the target's shape (a 1-D `[n]` tensor fits a `(1, n)` target), as in [`load`].
/// Nothing is written unless everything checks out and decodes.
///
/// # Errors
/// As [`load`].
///
/// # Panics
/// If two targets share a name.
#[track_caller]
pub fn load_tensors_into<T: Float>(
    path: impl AsRef<Path>,
    targets: &mut [(&str, &mut Mat<T>)],
) -> Result<Metadata> {
    let expected: Vec<(&str, (usize, usize))> = targets
        .iter()
        .map(|(name, m)| (*name, (m.nrows(), m.ncols())))
        .collect();
    let distinct: BTreeSet<&str> = expected.iter().map(|(n, _)| *n).collect();
    assert_eq!(
        distinct.len(),
        expected.len(),
        "load_tensors_into: two targets share a name"
    );
    let (values, metadata) = read_exact::<T>(path.as_ref(), &expected)?;
    for ((_, target), value) in targets.iter_mut().zip(values) {
        **target = value;
    }
    Ok(metadata)
}

// -------------------------------------------------------------------- encoding

/// The safetensors shape of an `(r, c)` matrix: `[c]` for a row vector, `[r, c]` otherwise.
fn file_shape(rows: usize, cols: usize) -> Vec<usize> {
    if rows == 1 {
        vec![cols]
    } else {
        vec![rows, cols]
    }
}

/// Whether a tensor of shape `shape` fills an `(r, c)` matrix.
fn fits(shape: &[usize], (rows, cols): (usize, usize)) -> bool {
    match *shape {
        [n] => rows == 1 && n == cols,
        [r, c] => r == rows && c == cols,
        _ => false,
    }
}

/// The whole file: length prefix, JSON header padded with spaces to a multiple of 8 bytes (as
/// the reference implementation aligns it), then each tensor's row-major little-endian data.
#[track_caller]
fn encode<T: Float>(tensors: &[(&str, MatRef<'_, T>)], metadata: &Metadata) -> Vec<u8> {
    let mut order: Vec<usize> = (0..tensors.len()).collect();
    order.sort_by_key(|&i| tensors[i].0);
    for w in order.windows(2) {
        let name = tensors[w[0]].0;
        assert!(
            name != tensors[w[1]].0,
            "save_tensors: the name `{name}` is used twice"
        );
    }
    for &(name, _) in tensors {
        assert!(
            !name.is_empty() && name != METADATA_KEY,
            "save_tensors: `{name}` is not a valid tensor name"
        );
    }

    let json = |s: &str| serde_json::to_string(s).expect("a string serialises");
    let dtype = json(&T::DTYPE.to_string());
    let size = T::DTYPE.bitsize() / 8;
    let mut header = String::from("{");
    if !metadata.is_empty() {
        header.push_str(&json(METADATA_KEY));
        header.push_str(":{");
        for (i, (k, v)) in metadata.iter().enumerate() {
            if i > 0 {
                header.push(',');
            }
            header.push_str(&format!("{}:{}", json(k), json(v)));
        }
        header.push('}');
    }
    let mut offset = 0usize;
    for (pos, &i) in order.iter().enumerate() {
        let (name, m) = tensors[i];
        let len = m.nrows() * m.ncols() * size;
        let shape = file_shape(m.nrows(), m.ncols());
        let shape: Vec<String> = shape.iter().map(usize::to_string).collect();
        if pos > 0 || !metadata.is_empty() {
            header.push(',');
        }
        header.push_str(&format!(
            "{}:{{\"dtype\":{dtype},\"shape\":[{}],\"data_offsets\":[{offset},{}]}}",
            json(name),
            shape.join(","),
            offset + len
        ));
        offset += len;
    }
    header.push('}');
    while header.len() % LEN_PREFIX != 0 {
        header.push(' ');
    }

    let mut bytes = Vec::with_capacity(LEN_PREFIX + header.len() + offset);
    bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for &i in &order {
        let m = tensors[i].1;
        for r in 0..m.nrows() {
            for c in 0..m.ncols() {
                m[(r, c)].to_le_bytes_vec(&mut bytes);
            }
        }
    }
    bytes
}

/// Row-major little-endian bytes into an `(rows, cols)` matrix. The length has been validated.
fn decode<T: Float>(bytes: &[u8], (rows, cols): (usize, usize)) -> Mat<T> {
    let size = T::DTYPE.bitsize() / 8;
    debug_assert_eq!(bytes.len(), rows * cols * size);
    Mat::from_fn(rows, cols, |r, c| {
        let at = (r * cols + c) * size;
        T::from_le_slice(&bytes[at..at + size])
    })
}

/// `<path>.tmp`, next to `path`.
fn temp_path(path: &Path) -> Option<PathBuf> {
    let mut name = path.file_name()?.to_owned();
    name.push(".tmp");
    Some(path.with_file_name(name))
}

/// Writes `bytes` to `<path>.tmp`, flushes it to disk, renames it over `path` and flushes the
/// directory entry, so that `path` holds either its old contents or all of `bytes`.
fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let io = |p: &Path, source| Error::Io {
        path: p.to_owned(),
        source,
    };
    let tmp = temp_path(path).ok_or_else(|| {
        io(
            path,
            std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                "the checkpoint path has no file name",
            ),
        )
    })?;
    let written = (|| {
        let mut f = File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })();
    if let Err(e) = written {
        // The temporary file is ours and incomplete; failing to remove it changes nothing. The
        // error names the file being written, which the temporary one was to become.
        let _ = fs::remove_file(&tmp);
        return Err(io(path, e));
    }
    if let Err(e) = fs::rename(&tmp, path) {
        let _ = fs::remove_file(&tmp);
        return Err(io(path, e));
    }
    sync_parent(path).map_err(|e| io(path, e))
}

/// Flushes the directory holding `path`, so that the rename itself survives a crash.
#[cfg(unix)]
fn sync_parent(path: &Path) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)?.sync_all()
}

/// Directories cannot be opened for flushing on this platform; the rename is still atomic.
#[cfg(not(unix))]
fn sync_parent(_path: &Path) -> std::io::Result<()> {
    Ok(())
}

// -------------------------------------------------------------------- decoding

/// A parsed file: its bytes and its validated header.
struct Parsed {
    bytes: Vec<u8>,
    header_len: usize,
    header: Header,
}

impl Parsed {
    fn tensor_bytes(&self, info: &TensorInfo) -> &[u8] {
        let start = LEN_PREFIX + self.header_len;
        &self.bytes[start + info.data_offsets.0..start + info.data_offsets.1]
    }

    fn metadata(&self) -> Metadata {
        self.header
            .metadata()
            .iter()
            .flatten()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect()
    }
}

/// Reads and parses `path`; the safetensors parser checks that the header is well formed and
/// that the tensors exactly tile the body.
fn read_file(path: &Path) -> Result<Parsed> {
    let bytes = fs::read(path).map_err(|source| Error::Io {
        path: path.to_owned(),
        source,
    })?;
    match SafeTensors::read_metadata(&bytes) {
        Ok((header_len, header)) => Ok(Parsed {
            bytes,
            header_len,
            header,
        }),
        Err(e) => Err(Error::CorruptCheckpoint {
            path: path.to_owned(),
            reason: explain(&e, &bytes),
        }),
    }
}

/// A sentence on what is wrong with a file the parser rejected, with the sizes involved.
fn explain(e: &SafeTensorError, bytes: &[u8]) -> String {
    let len = bytes.len();
    let declared = bytes
        .get(..LEN_PREFIX)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")));
    match e {
        SafeTensorError::HeaderTooSmall => {
            format!("the file is {len} bytes long, too short for the {LEN_PREFIX}-byte header length (truncated?)")
        }
        SafeTensorError::InvalidHeaderLength => format!(
            "the header is declared as {} bytes but only {} bytes follow the length prefix (truncated header?)",
            declared.unwrap_or(0),
            len.saturating_sub(LEN_PREFIX)
        ),
        SafeTensorError::HeaderTooLarge => format!(
            "the declared header length {} exceeds the format's limit (not a safetensors file?)",
            declared.unwrap_or(0)
        ),
        SafeTensorError::MetadataIncompleteBuffer => {
            let header_len = declared.unwrap_or(0) as usize;
            let body = len.saturating_sub(LEN_PREFIX + header_len);
            match bytes.get(LEN_PREFIX..LEN_PREFIX + header_len).and_then(declared_body_len) {
                Some(want) if body < want => format!(
                    "the header describes {want} bytes of tensor data but only {body} follow it (truncated body)"
                ),
                Some(want) => format!("the header describes {want} bytes of tensor data but {body} follow it"),
                None => format!("the tensor data does not match the header ({body} bytes follow it)"),
            }
        }
        other => format!("invalid safetensors header: {other}"),
    }
}

/// The body length a (parseable) header describes: the largest end offset of its tensors.
fn declared_body_len(header: &[u8]) -> Option<usize> {
    let value: serde_json::Value = serde_json::from_slice(header).ok()?;
    let mut end = 0;
    for (name, info) in value.as_object()? {
        if name != METADATA_KEY {
            end = end.max(info.get("data_offsets")?.get(1)?.as_u64()? as usize);
        }
    }
    Some(end)
}

#[track_caller]
fn check_dtype<T: Float>(path: &Path, name: &str, info: &TensorInfo) -> Result<()> {
    if info.dtype == T::DTYPE {
        Ok(())
    } else {
        Err(Error::DtypeMismatch {
            path: path.to_owned(),
            name: name.to_owned(),
            expected: T::DTYPE.to_string(),
            found: info.dtype.to_string(),
        })
    }
}

/// Reads `path`, checks that it holds exactly the `expected` names with dtype `T` and fitting
/// shapes, and decodes them in the order of `expected`. Changes nothing outside.
fn read_exact<T: Float>(
    path: &Path,
    expected: &[(&str, (usize, usize))],
) -> Result<(Vec<Mat<T>>, Metadata)> {
    let file = read_file(path)?;
    let wanted: BTreeSet<&str> = expected.iter().map(|(n, _)| *n).collect();
    for &(name, _) in expected {
        if file.header.info(name).is_none() {
            return Err(Error::MissingTensor {
                path: path.to_owned(),
                name: name.to_owned(),
            });
        }
    }
    let present: BTreeSet<String> = file.header.tensors().into_keys().collect();
    if let Some(extra) = present.iter().find(|n| !wanted.contains(n.as_str())) {
        return Err(Error::UnexpectedTensor {
            path: path.to_owned(),
            name: extra.clone(),
        });
    }
    let mut infos = Vec::with_capacity(expected.len());
    for &(name, shape) in expected {
        let info = file.header.info(name).expect("presence checked above");
        check_dtype::<T>(path, name, info)?;
        if !fits(&info.shape, shape) {
            return Err(Error::ShapeMismatch {
                path: path.to_owned(),
                name: name.to_owned(),
                expected: file_shape(shape.0, shape.1),
                found: info.shape.clone(),
            });
        }
        infos.push((info, shape));
    }
    let values = infos
        .into_iter()
        .map(|(info, shape)| decode::<T>(file.tensor_bytes(info), shape))
        .collect();
    Ok((values, file.metadata()))
}
