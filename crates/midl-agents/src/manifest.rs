//! `manifest.json`: what ties a folder's files together. A checkpoint folder and a finished run
//! folder each end with one, written after every file it lists (but a finished run's
//! `result.json`, which comes after it, so that it marks a complete folder): the run's id (a hash of its
//! resolved config, so a file of another seed's or another config's run is told apart), its
//! phase, the environment step, and every file's size and SHA-256. Reading checks each of them
//! and refuses the first mismatch naming the file, so a truncated file, a flipped bit, an edited
//! counter or a file copied in from another run or step never loads silently.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::output::RunDir;
use crate::{Error, Result};

/// The manifest's file name.
pub const FILE: &str = "manifest.json";
/// The version of the manifest's layout.
const FORMAT: u32 = 1;

/// One file's size and checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Sum {
    bytes: u64,
    sha256: String,
}

/// A folder's manifest.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct Manifest {
    format: u32,
    /// [`run_id`] of the run's resolved config.
    pub run: String,
    /// `pretrain` or `finetune`.
    pub phase: String,
    /// The environment steps done when the listed files were written.
    pub step: usize,
    files: BTreeMap<String, Sum>,
}

/// The id of the run whose resolved config (as written to `config.toml`) is `config_toml`: the
/// first 16 hex digits of its SHA-256.
pub(crate) fn run_id(config_toml: &str) -> String {
    hex(&Sha256::digest(config_toml.as_bytes()))[..16].to_owned()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// The size and SHA-256 of the file at `path`, read in 1 MiB blocks.
fn sum(path: &Path) -> std::io::Result<Sum> {
    let mut file = File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    let mut bytes = 0u64;
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        bytes += n as u64;
    }
    Ok(Sum {
        bytes,
        sha256: hex(&hasher.finalize()),
    })
}

fn bad(path: &Path, reason: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_owned(),
        reason: reason.into(),
    }
}

impl Manifest {
    /// Checksums the files `names` in `dir` and writes the manifest there (atomically, last).
    pub(crate) fn write(
        dir: &RunDir,
        names: &[String],
        run: String,
        phase: &str,
        step: usize,
    ) -> Result<()> {
        Self::write_before(dir, names, None, run, phase, step)
    }

    /// As [`Manifest::write`], and also lists `last`, a file not yet written, by the bytes it
    /// will hold: the caller writes it after the manifest, so that its presence means every
    /// other file and the manifest are complete.
    pub(crate) fn write_before(
        dir: &RunDir,
        names: &[String],
        last: Option<(&str, &[u8])>,
        run: String,
        phase: &str,
        step: usize,
    ) -> Result<()> {
        let mut files = BTreeMap::new();
        for name in names {
            let path = dir.path().join(name);
            let s = sum(&path).map_err(|source| Error::Io { path, source })?;
            files.insert(name.clone(), s);
        }
        if let Some((name, bytes)) = last {
            let s = Sum {
                bytes: bytes.len() as u64,
                sha256: hex(&Sha256::digest(bytes)),
            };
            files.insert(name.to_owned(), s);
        }
        let manifest = Manifest {
            format: FORMAT,
            run,
            phase: phase.to_owned(),
            step,
            files,
        };
        let json = serde_json::to_string_pretty(&manifest).expect("a manifest serialises") + "\n";
        dir.write(FILE, json.as_bytes())?;
        Ok(())
    }

    /// Reads the manifest of `dir` and checks every file it lists; `run` and `phase`, when
    /// given, must match its own.
    pub(crate) fn verify(dir: &Path, run: Option<&str>, phase: Option<&str>) -> Result<Self> {
        let path = dir.join(FILE);
        let text = std::fs::read(&path).map_err(|e| {
            bad(
                &path,
                format!("it cannot be read ({e}), so the folder is incomplete"),
            )
        })?;
        let m: Manifest = serde_json::from_slice(&text)
            .map_err(|e| bad(&path, format!("it is not a midl manifest: {e}")))?;
        if m.format != FORMAT {
            return Err(bad(
                &path,
                format!("manifest format {} (this midl reads {FORMAT})", m.format),
            ));
        }
        if let Some(run) = run {
            if m.run != run {
                return Err(bad(
                    &path,
                    format!(
                        "it belongs to run {}, not to this folder's run {run} (of its config.toml)",
                        m.run
                    ),
                ));
            }
        }
        if let Some(phase) = phase {
            if m.phase != phase {
                return Err(bad(
                    &path,
                    format!("it is of a {} run, not a {phase} run", m.phase),
                ));
            }
        }
        for (name, want) in &m.files {
            if name.contains('/') || name.contains("..") {
                return Err(bad(&path, format!("it lists `{name}`, outside its folder")));
            }
            let file = dir.join(name);
            let got = sum(&file).map_err(|e| bad(&file, format!("it cannot be read: {e}")))?;
            if got.bytes != want.bytes {
                return Err(bad(
                    &file,
                    format!(
                        "{} bytes where the manifest says {} (truncated or replaced)",
                        got.bytes, want.bytes
                    ),
                ));
            }
            if got.sha256 != want.sha256 {
                return Err(bad(
                    &file,
                    "its checksum differs from the manifest's (the file was changed or replaced)",
                ));
            }
        }
        Ok(m)
    }

    /// Whether the manifest lists `name`.
    pub(crate) fn lists(&self, name: &str) -> bool {
        self.files.contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn folder(tag: &str) -> RunDir {
        let path = std::env::temp_dir().join(format!("midl-manifest-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&path);
        RunDir::create(&path).unwrap()
    }

    #[test]
    fn the_sha256_of_a_known_text() {
        // FIPS 180-2's example "abc".
        assert_eq!(
            hex(&Sha256::digest(b"abc")),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn a_changed_truncated_or_missing_file_is_refused_by_name() {
        let dir = folder("refuse");
        dir.write("a.bin", &[1, 2, 3, 4]).unwrap();
        dir.write("b.json", b"{}").unwrap();
        let names = vec!["a.bin".to_owned(), "b.json".to_owned()];
        Manifest::write(&dir, &names, "r1".into(), "pretrain", 7).unwrap();
        let m = Manifest::verify(dir.path(), Some("r1"), Some("pretrain")).unwrap();
        assert_eq!((m.step, m.lists("a.bin"), m.lists("c")), (7, true, false));

        let err = Manifest::verify(dir.path(), Some("r2"), None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("belongs to run r1"), "{err}");
        let err = Manifest::verify(dir.path(), None, Some("finetune"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("pretrain run"), "{err}");

        dir.write("a.bin", &[1, 2, 3, 5]).unwrap();
        let err = Manifest::verify(dir.path(), None, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("a.bin") && err.contains("checksum"), "{err}");
        dir.write("a.bin", &[1, 2, 3]).unwrap();
        let err = Manifest::verify(dir.path(), None, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("a.bin") && err.contains("3 bytes"), "{err}");
        std::fs::remove_file(dir.path().join("b.json")).unwrap();
        dir.write("a.bin", &[1, 2, 3, 4]).unwrap();
        let err = Manifest::verify(dir.path(), None, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("b.json"), "{err}");
        std::fs::remove_file(dir.path().join(FILE)).unwrap();
        let err = Manifest::verify(dir.path(), None, None)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("manifest.json") && err.contains("incomplete"),
            "{err}"
        );
        std::fs::remove_dir_all(dir.path()).unwrap();
    }
}
