//! A run's output folder: every file is written atomically (to a temporary name in the same
//! folder, flushed, then renamed over the final name), so a reader never sees half a file and an
//! interrupted run leaves either the old file or the new one.
//!
//! A run claims its folder: it holds an exclusive lock on `.lock` inside it for as long as it
//! writes there, so a second process on the same folder is refused at once instead of
//! interleaving its files; and a folder that already holds a run's files is refused unless the
//! caller asks to overwrite it (or resumes it). Files of other programs in the folder (a
//! scheduler's log) are never touched.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::{Error, Result};

/// The lock file inside a claimed run folder.
const LOCK: &str = ".lock";

/// The names midl writes into a run folder (besides `*.safetensors` and the temporary
/// `.NAME.tmp` files): a folder holding any of them holds a run.
const RUN_FILES: &[&str] = &[
    "launch.json",
    "config.toml",
    "metrics.csv",
    "result.json",
    "visits.csv",
    crate::manifest::FILE,
    crate::checkpoint::DIR,
    "checkpoint.old",
    "checkpoint.tmp",
];

/// Whether `name` is one of the files a run writes.
fn is_run_file(name: &str) -> bool {
    RUN_FILES.contains(&name)
        || name.ends_with(".safetensors")
        || (name.starts_with('.') && name.ends_with(".tmp"))
}

/// What the folder at `path` holds, as far as a new run there is concerned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Holds {
    /// Nothing of a run (missing, empty, or only other programs' files).
    Nothing,
    /// A run that finished (`result.json`).
    Finished,
    /// A run that failed (`result.json` with the failed status).
    Failed,
    /// A run that did not finish (killed or stopped): `--resume` continues it.
    Unfinished,
    /// Some of a run's files, but no launch record.
    Partial,
}

fn holds(path: &Path) -> Result<Holds> {
    let entries = match fs::read_dir(path) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Holds::Nothing),
        Err(source) => {
            return Err(Error::Io {
                path: path.to_owned(),
                source,
            })
        }
    };
    let mut any = false;
    for entry in entries {
        let entry = entry.map_err(|source| Error::Io {
            path: path.to_owned(),
            source,
        })?;
        any |= is_run_file(&entry.file_name().to_string_lossy());
    }
    Ok(if !any {
        Holds::Nothing
    } else if crate::run::failure_of(path).is_some() {
        Holds::Failed
    } else if path.join("result.json").exists() {
        Holds::Finished
    } else if path.join("launch.json").exists() {
        Holds::Unfinished
    } else {
        Holds::Partial
    })
}

/// Refuses `path` as a new run's output folder if it holds a run's files and `overwrite` is
/// off, with what to do instead. Also checked, under the lock, when the run claims the folder.
pub(crate) fn check_out(path: &Path, overwrite: bool) -> Result<()> {
    if path.exists() && !path.is_dir() {
        return Err(Error::OutFolder {
            path: path.to_owned(),
            reason: "it is a file, not a folder".into(),
        });
    }
    let reason = match holds(path)? {
        Holds::Nothing => return Ok(()),
        _ if overwrite => return Ok(()),
        Holds::Finished => {
            "it holds a finished run; choose another --out, or give --overwrite to replace it"
                .to_owned()
        }
        Holds::Failed => {
            "it holds a run that failed (its result.json says where and why); choose another --out, or give --overwrite to start it over"
                .to_owned()
        }
        Holds::Unfinished => format!(
            "it holds a run that did not finish; continue it with --resume {}, or give --overwrite to start it over",
            path.display()
        ),
        Holds::Partial => {
            "it holds some of a run's files; choose another --out, or give --overwrite to replace them"
                .to_owned()
        }
    };
    Err(Error::OutFolder {
        path: path.to_owned(),
        reason,
    })
}

/// The folder a run writes into, and while it was claimed, the lock on it.
#[derive(Debug, Clone)]
pub struct RunDir {
    path: PathBuf,
    lock: Option<Arc<fs::File>>,
}

impl RunDir {
    /// Creates the folder (and its parents) if needed.
    pub fn create(path: &Path) -> Result<Self> {
        fs::create_dir_all(path).map_err(|source| Error::Io {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            lock: None,
        })
    }

    /// Creates the folder if needed and takes its lock, refusing it if another process holds
    /// the lock. `fresh` (a new run) also refuses a folder holding a run's files unless
    /// `overwrite`, and then removes them; a resume passes `fresh = false`.
    pub(crate) fn claim(path: &Path, fresh: bool, overwrite: bool) -> Result<Self> {
        if fresh {
            check_out(path, overwrite)?;
        }
        let mut dir = Self::create(path)?;
        let lock_path = path.join(LOCK);
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|source| Error::Io {
                path: lock_path.clone(),
                source,
            })?;
        match file.try_lock() {
            Ok(()) => {}
            Err(fs::TryLockError::WouldBlock) => {
                return Err(Error::OutFolder {
                    path: path.to_owned(),
                    reason: format!(
                        "another process is writing into it (it holds {})",
                        lock_path.display()
                    ),
                })
            }
            Err(fs::TryLockError::Error(source)) => {
                return Err(Error::Io {
                    path: lock_path,
                    source,
                })
            }
        }
        dir.lock = Some(Arc::new(file));
        if fresh {
            // Again under the lock: another process may have written between the two looks.
            check_out(path, overwrite)?;
            dir.clear()?;
        }
        Ok(dir)
    }

    /// Removes every file a run writes from the folder, and nothing else.
    pub(crate) fn clear(&self) -> Result<()> {
        let entries = fs::read_dir(&self.path).map_err(|source| Error::Io {
            path: self.path.clone(),
            source,
        })?;
        for entry in entries {
            let entry = entry.map_err(|source| Error::Io {
                path: self.path.clone(),
                source,
            })?;
            if !is_run_file(&entry.file_name().to_string_lossy()) {
                continue;
            }
            let path = entry.path();
            let gone = if path.is_dir() {
                fs::remove_dir_all(&path)
            } else {
                fs::remove_file(&path)
            };
            gone.map_err(|source| Error::Io { path, source })?;
        }
        Ok(())
    }

    /// The folder.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes `contents` to `name` inside the folder atomically.
    pub fn write(&self, name: &str, contents: &[u8]) -> Result<PathBuf> {
        let target = self.path.join(name);
        let tmp = self.path.join(format!(".{name}.tmp"));
        let io = |source| Error::Io {
            path: target.clone(),
            source,
        };
        let written = (|| {
            let mut file = fs::File::create(&tmp)?;
            file.write_all(contents)?;
            file.sync_all()?;
            drop(file);
            fs::rename(&tmp, &target)
        })();
        if let Err(source) = written {
            // Half a file (a full disk) stays under no name; failing to remove it changes
            // nothing.
            let _ = fs::remove_file(&tmp);
            return Err(io(source));
        }
        Ok(target)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn root(tag: &str) -> PathBuf {
        let p = std::env::temp_dir().join(format!("midl-output-{tag}-{}", std::process::id()));
        let _ = fs::remove_dir_all(&p);
        p
    }

    #[test]
    fn a_claimed_folder_refuses_a_second_claim_until_released() {
        let path = root("lock");
        let first = RunDir::claim(&path, true, false).unwrap();
        let err = RunDir::claim(&path, false, false).unwrap_err().to_string();
        assert!(err.contains("another process is writing"), "{err}");
        drop(first);
        RunDir::claim(&path, false, false).unwrap();
        fs::remove_dir_all(path).unwrap();
    }

    #[test]
    fn a_folder_with_a_run_is_refused_unless_overwritten_and_other_files_stay() {
        let path = root("claim");
        let dir = RunDir::claim(&path, true, false).unwrap();
        dir.write("midl.log", b"a scheduler's log").unwrap();
        drop(dir);
        // Only another program's file: accepted.
        let dir = RunDir::claim(&path, true, false).unwrap();
        dir.write("launch.json", b"{}").unwrap();
        dir.write("model.safetensors", b"x").unwrap();
        drop(dir);
        let err = RunDir::claim(&path, true, false).unwrap_err().to_string();
        assert!(
            err.contains("did not finish") && err.contains("--resume"),
            "{err}"
        );
        fs::write(path.join("result.json"), b"{}").unwrap();
        let err = RunDir::claim(&path, true, false).unwrap_err().to_string();
        assert!(
            err.contains("finished run") && err.contains("--overwrite"),
            "{err}"
        );
        let dir = RunDir::claim(&path, true, true).unwrap();
        let mut names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, [".lock", "midl.log"]);
        let file = path.join("file");
        fs::write(&file, b"").unwrap();
        let err = check_out(&file, true).unwrap_err().to_string();
        assert!(err.contains("not a folder"), "{err}");
        fs::remove_dir_all(path).unwrap();
    }

    #[test]
    fn write_replaces_the_file_and_leaves_no_temporary() {
        let root = std::env::temp_dir().join(format!("midl-output-test-{}", std::process::id()));
        let dir = RunDir::create(&root.join("run")).unwrap();
        dir.write("a.txt", b"one").unwrap();
        dir.write("a.txt", b"two").unwrap();
        assert_eq!(fs::read_to_string(dir.path().join("a.txt")).unwrap(), "two");
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("a.txt")]);
        fs::remove_dir_all(root).unwrap();
    }
}
