//! `cargo xtask setup-mujoco`: fetches the pinned MuJoCo library and dm_control's model files
//! into the ignored folder `.mujoco/` of the workspace.
//!
//! Versions and hashes are the ones the MuJoCo reference note records (its sections 2, 3 and
//! 10): mujoco-rs 7.0.0 links exactly MuJoCo 3.17.0, and dm-control 1.0.50 is the newest release
//! that accepts that MuJoCo. Both wheels come from the Python package registry through its
//! ordinary client, `python3 -m pip download --require-hashes`, with explicit platform tags so
//! that the result does not depend on the local Python version. Python's own `zipfile` and
//! `hashlib` unpack the few files needed and hash the library, so the xtask gains no dependency.
//!
//! What lands in `.mujoco/` (nothing of it is committed):
//! - `lib/libmujoco.so.3.17.0` and the symlink `lib/libmujoco.so` that mujoco-rs's build script
//!   looks for (`MUJOCO_DYNAMIC_LINK_DIR` in `.cargo/config.toml` points there);
//! - `dm_control/suite/*.xml`, `dm_control/suite/common/*.xml` and `dm_control/third_party/kinova/`
//!   (XMLs and meshes) and `dm_control/entities/props/duplo/duplo2x4.xml` (the Duplo brick of
//!   URLB's jaco reach), keeping the wheel's layout so that includes and `meshdir` resolve
//!   (`MIDL_DM_CONTROL_DIR` points there);
//! - `gymnasium/envs/mujoco/assets/swimmer.xml`, Gymnasium's Swimmer model, beside
//!   `dm_control/` as the two packages sit in an installed Python environment;
//! - `licenses/`: MuJoCo's, dm_control's and Gymnasium's licence files from the wheels, and the Kinova
//!   assets' BSD-3-Clause notice, which the wheel does not carry;
//! - `SETUP_COMPLETE`, written last, naming the versions and hashes; when it is present and
//!   the files are in place, a second run does nothing.

use std::fs;
use std::io::ErrorKind;
use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, ensure, Context, Result};

/// The MuJoCo version mujoco-rs 7.0.0+mj-3.17.0 requires exactly (its runtime version check).
pub const MUJOCO_VERSION: &str = "3.17.0";

/// The dm-control release whose wheel carries the suite XMLs (reference §3: 1.0.52 needs
/// MuJoCo ≥ 4.0.1; 1.0.50 needs ≥ 3.17.0).
pub const DM_CONTROL_VERSION: &str = "1.0.50";

/// sha256 of the `mujoco==3.17.0` cp312 manylinux_2_28 x86-64 wheel (reference §2).
const MUJOCO_WHEEL_SHA256: &str =
    "42371356efe53a5f5f73ed03fcb967bdf04048017f80e2fca01e71a360e42da2";

/// sha256 of `dm_control-1.0.50-py3-none-any.whl` (reference §2).
const DM_CONTROL_WHEEL_SHA256: &str =
    "5434e1e51ff69016867426da7df6064b18d140e4d0a628f879bbcf0e7d0a586d";

/// The Gymnasium release whose wheel carries Swimmer-v5's `swimmer.xml`.
pub const GYMNASIUM_VERSION: &str = "1.4.0";

/// sha256 of `gymnasium-1.4.0-py3-none-any.whl`.
const GYMNASIUM_WHEEL_SHA256: &str =
    "1cb947c59e7c72d8eabb2c2274c00cd20948e69f8452a9ef4092223be24fdf0e";

/// sha256 of `mujoco/libmujoco.so.3.17.0` inside the wheel, the same in every CPython tag
/// (reference §2).
const LIB_SHA256: &str = "23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad";

/// The library's file name, as its SONAME.
const LIB_NAME: &str = "libmujoco.so.3.17.0";

/// The folder, below the workspace root, that receives everything (ignored by git).
pub const DIR_NAME: &str = ".mujoco";

/// The Kinova Jaco assets' licence: BSD-3-Clause, copyright Kinova (2017) and the dm_control
/// authors (2018), as dm_control's source tree states; the wheel ships the files without it.
const KINOVA_NOTICE: &str = "\
The Kinova Jaco model files under dm_control/third_party/kinova/ (XMLs and meshes) are
distributed under the BSD 3-Clause licence: Copyright 2017 Kinova Inc., Copyright 2018 The
dm_control Authors.

Redistribution and use in source and binary forms, with or without modification, are permitted
provided that the following conditions are met:

1. Redistributions of source code must retain the above copyright notice, this list of
   conditions and the following disclaimer.
2. Redistributions in binary form must reproduce the above copyright notice, this list of
   conditions and the following disclaimer in the documentation and/or other materials provided
   with the distribution.
3. Neither the name of the copyright holder nor the names of its contributors may be used to
   endorse or promote products derived from this software without specific prior written
   permission.

THIS SOFTWARE IS PROVIDED BY THE COPYRIGHT HOLDERS AND CONTRIBUTORS \"AS IS\" AND ANY EXPRESS OR
IMPLIED WARRANTIES, INCLUDING, BUT NOT LIMITED TO, THE IMPLIED WARRANTIES OF MERCHANTABILITY AND
FITNESS FOR A PARTICULAR PURPOSE ARE DISCLAIMED. IN NO EVENT SHALL THE COPYRIGHT HOLDER OR
CONTRIBUTORS BE LIABLE FOR ANY DIRECT, INDIRECT, INCIDENTAL, SPECIAL, EXEMPLARY, OR CONSEQUENTIAL
DAMAGES (INCLUDING, BUT NOT LIMITED TO, PROCUREMENT OF SUBSTITUTE GOODS OR SERVICES; LOSS OF USE,
DATA, OR PROFITS; OR BUSINESS INTERRUPTION) HOWEVER CAUSED AND ON ANY THEORY OF LIABILITY, WHETHER
IN CONTRACT, STRICT LIABILITY, OR TORT (INCLUDING NEGLIGENCE OR OTHERWISE) ARISING IN ANY WAY OUT
OF THE USE OF THIS SOFTWARE, EVEN IF ADVISED OF THE POSSIBILITY OF SUCH DAMAGE.
";

/// Unpacks the needed members of the three wheels and prints the file count and the library's
/// sha256.
///
/// argv: mujoco wheel, dm-control wheel, gymnasium wheel, destination folder. A member is kept
/// when its path matches one of the rules; the wheels' `dm_control/` and `gymnasium/` prefixes
/// are kept, MuJoCo's library goes to `lib/` and the licence files to `licenses/<project>/`.
const EXTRACT_PY: &str = r#"
import hashlib, os, sys, zipfile
mj_wheel, dmc_wheel, gym_wheel, dest = sys.argv[1:5]
def put(zf, member, target):
    target = os.path.join(dest, target)
    os.makedirs(os.path.dirname(target), exist_ok=True)
    with zf.open(member) as src, open(target, "wb") as out:
        out.write(src.read())
    return target
count = 0
with zipfile.ZipFile(mj_wheel) as zf:
    names = zf.namelist()
    lib = "mujoco/libmujoco.so.3.17.0"
    if lib not in names:
        sys.exit("the mujoco wheel has no " + lib)
    path = put(zf, lib, "lib/libmujoco.so.3.17.0")
    os.chmod(path, 0o755)
    count += 1
    for n in names:
        if n.startswith("mujoco-3.17.0.dist-info/licenses/") and not n.endswith("/"):
            put(zf, n, "licenses/mujoco/" + n.split("/licenses/", 1)[1]); count += 1
with zipfile.ZipFile(dmc_wheel) as zf:
    for n in zf.namelist():
        if n.endswith("/"):
            continue
        suite = n.startswith("dm_control/suite/") and n.endswith(".xml") and (
            n.count("/") == 2 or n.startswith("dm_control/suite/common/"))
        kinova = n.startswith("dm_control/third_party/kinova/")
        duplo = n == "dm_control/entities/props/duplo/duplo2x4.xml"
        if suite or kinova or duplo:
            put(zf, n, n); count += 1
        elif n.startswith("dm_control-1.0.50.dist-info/licenses/"):
            put(zf, n, "licenses/dm_control/" + n.split("/licenses/", 1)[1]); count += 1
with zipfile.ZipFile(gym_wheel) as zf:
    for n in zf.namelist():
        if n == "gymnasium/envs/mujoco/assets/swimmer.xml":
            put(zf, n, n); count += 1
        elif n.startswith("gymnasium-1.4.0.dist-info/licenses/") and not n.endswith("/"):
            put(zf, n, "licenses/gymnasium/" + n.split("/licenses/", 1)[1]); count += 1
for required in ["gymnasium/envs/mujoco/assets/swimmer.xml",
                 "dm_control/suite/walker.xml", "dm_control/suite/common/visual.xml",
                 "dm_control/third_party/kinova/jaco_arm.xml",
                 "dm_control/entities/props/duplo/duplo2x4.xml"]:
    if not os.path.isfile(os.path.join(dest, required)):
        sys.exit("the dm-control wheel has no " + required)
with open(os.path.join(dest, "lib/libmujoco.so.3.17.0"), "rb") as f:
    digest = hashlib.sha256(f.read()).hexdigest()
print(count, digest)
"#;

/// The contents of `SETUP_COMPLETE`: what was installed, so that a change of pins redoes it.
fn stamp() -> String {
    format!(
        "mujoco {MUJOCO_VERSION} wheel sha256 {MUJOCO_WHEEL_SHA256}\n\
         {LIB_NAME} sha256 {LIB_SHA256}\n\
         dm-control {DM_CONTROL_VERSION} wheel sha256 {DM_CONTROL_WHEEL_SHA256}\n\
         gymnasium {GYMNASIUM_VERSION} wheel sha256 {GYMNASIUM_WHEEL_SHA256}\n"
    )
}

/// Parses the arguments of `setup-mujoco` (there are none besides `--help`); returns whether
/// help was asked for.
pub fn parse_args(args: &[String]) -> Result<bool> {
    match args {
        [] => Ok(false),
        [flag] if flag == "-h" || flag == "--help" => Ok(true),
        _ => bail!("`setup-mujoco` takes no arguments, got {args:?}"),
    }
}

/// Whether the workspace at `root` has MuJoCo set up (by [`setup`]) with the current pins.
pub(crate) fn is_set_up(root: &Path) -> bool {
    is_complete(&root.join(DIR_NAME))
}

/// Whether `dir` already holds a complete set-up with the current pins.
fn is_complete(dir: &Path) -> bool {
    let stamp_ok = fs::read_to_string(dir.join("SETUP_COMPLETE")).is_ok_and(|s| s == stamp());
    stamp_ok
        && dir.join("lib").join(LIB_NAME).is_file()
        && dir.join("lib/libmujoco.so").is_file()
        && dir.join("dm_control/suite/walker.xml").is_file()
        && dir
            .join("dm_control/entities/props/duplo/duplo2x4.xml")
            .is_file()
        && dir
            .join("gymnasium/envs/mujoco/assets/swimmer.xml")
            .is_file()
        && dir.join("licenses/kinova/LICENSE").is_file()
}

/// Checks that `python3 -m pip` runs; the error is one sentence saying what is missing.
fn check_python(python: &str) -> Result<()> {
    let output = match Command::new(python)
        .args(["-m", "pip", "--version"])
        .output()
    {
        Ok(output) => output,
        Err(err) if err.kind() == ErrorKind::NotFound => bail!(
            "`{python}` is not on PATH; `cargo xtask setup-mujoco` needs Python 3 with pip to \
             download the pinned mujoco, dm-control and gymnasium wheels"
        ),
        Err(err) => return Err(err).with_context(|| format!("running `{python} -m pip`")),
    };
    ensure!(
        output.status.success(),
        "`{python} -m pip` does not run ({}); install pip for {python} (for example \
         `{python} -m ensurepip --user`) and run `cargo xtask setup-mujoco` again",
        String::from_utf8_lossy(&output.stderr).trim()
    );
    Ok(())
}

/// Runs the set-up into `<root>/.mujoco` with the interpreter `python`; a no-op (that says so)
/// when it is already complete.
pub fn setup(root: &Path, python: &str) -> Result<()> {
    let dir = root.join(DIR_NAME);
    if is_complete(&dir) {
        println!(
            "MuJoCo {MUJOCO_VERSION}, dm-control {DM_CONTROL_VERSION} and gymnasium \
             {GYMNASIUM_VERSION}'s files are already set up in {}; nothing to do",
            dir.display()
        );
        return Ok(());
    }
    check_python(python)?;
    // Start from a clean slate: whatever an interrupted run left behind goes.
    let _ = fs::remove_file(dir.join("SETUP_COMPLETE"));
    for sub in ["lib", "dm_control", "gymnasium", "licenses", "wheels"] {
        let path = dir.join(sub);
        if path.exists() {
            fs::remove_dir_all(&path).with_context(|| format!("removing {}", path.display()))?;
        }
    }
    let wheels = dir.join("wheels");
    fs::create_dir_all(&wheels).with_context(|| format!("creating {}", wheels.display()))?;
    let requirements = wheels.join("requirements.txt");
    fs::write(
        &requirements,
        format!(
            "mujoco=={MUJOCO_VERSION} --hash=sha256:{MUJOCO_WHEEL_SHA256}\n\
             dm-control=={DM_CONTROL_VERSION} --hash=sha256:{DM_CONTROL_WHEEL_SHA256}\n\
             gymnasium=={GYMNASIUM_VERSION} --hash=sha256:{GYMNASIUM_WHEEL_SHA256}\n"
        ),
    )
    .with_context(|| format!("writing {}", requirements.display()))?;

    println!(
        "downloading mujoco {MUJOCO_VERSION}, dm-control {DM_CONTROL_VERSION} and gymnasium \
         {GYMNASIUM_VERSION} with pip"
    );
    let status = Command::new(python)
        .args([
            "-m",
            "pip",
            "download",
            "--quiet",
            "--disable-pip-version-check",
        ])
        .args(["--no-deps", "--require-hashes", "--only-binary=:all:"])
        .args(["--python-version", "3.12", "--implementation", "cp"])
        .args(["--platform", "manylinux_2_28_x86_64"])
        .arg("-r")
        .arg(&requirements)
        .arg("-d")
        .arg(&wheels)
        .status()
        .with_context(|| format!("running `{python} -m pip download`"))?;
    ensure!(
        status.success(),
        "`pip download` of the pinned mujoco, dm-control and gymnasium wheels failed ({status}); see its \
         output above"
    );
    let find = |prefix: &str| -> Result<PathBuf> {
        let mut found = Vec::new();
        for entry in fs::read_dir(&wheels)? {
            let path = entry?.path();
            let name = path.file_name().unwrap_or_default().to_string_lossy();
            if name.starts_with(prefix) && name.ends_with(".whl") {
                found.push(path);
            }
        }
        match found.as_slice() {
            [one] => Ok(one.clone()),
            _ => bail!(
                "expected one `{prefix}*.whl` in {}, found {}",
                wheels.display(),
                found.len()
            ),
        }
    };
    let mj_wheel = find(&format!("mujoco-{MUJOCO_VERSION}-"))?;
    let dmc_wheel = find(&format!("dm_control-{DM_CONTROL_VERSION}-"))?;
    let gym_wheel = find(&format!("gymnasium-{GYMNASIUM_VERSION}-"))?;

    let output = Command::new(python)
        .args(["-c", EXTRACT_PY])
        .arg(&mj_wheel)
        .arg(&dmc_wheel)
        .arg(&gym_wheel)
        .arg(&dir)
        .output()
        .with_context(|| format!("running `{python}` to unpack the wheels"))?;
    ensure!(
        output.status.success(),
        "unpacking the wheels failed: {}",
        String::from_utf8_lossy(&output.stderr).trim()
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    let (count, digest) = stdout
        .trim()
        .split_once(' ')
        .context("the unpacking script printed no file count and hash")?;
    ensure!(
        digest == LIB_SHA256,
        "{LIB_NAME} from the wheel has sha256 {digest}, not the pinned {LIB_SHA256}"
    );
    let link = dir.join("lib/libmujoco.so");
    std::os::unix::fs::symlink(LIB_NAME, &link)
        .with_context(|| format!("creating the symlink {}", link.display()))?;
    let kinova = dir.join("licenses/kinova");
    fs::create_dir_all(&kinova)?;
    fs::write(kinova.join("LICENSE"), KINOVA_NOTICE)?;
    fs::remove_dir_all(&wheels).with_context(|| format!("removing {}", wheels.display()))?;
    fs::write(dir.join("SETUP_COMPLETE"), stamp())?;
    println!(
        "unpacked {count} files into {}: {LIB_NAME} (sha256 checked), dm_control's suite and \
         kinova model files, Gymnasium's swimmer.xml, and their licences",
        dir.display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arguments_are_refused_except_help() {
        assert!(!parse_args(&[]).unwrap());
        assert!(parse_args(&["--help".to_owned()]).unwrap());
        let err = parse_args(&["--force".to_owned()]).unwrap_err().to_string();
        assert!(err.contains("takes no arguments"), "{err}");
    }

    #[test]
    fn a_missing_python_is_one_clear_sentence() {
        let err = check_python("python3-that-does-not-exist")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("`python3-that-does-not-exist` is not on PATH;")
                && err.contains("needs Python 3 with pip"),
            "{err}"
        );
    }

    #[test]
    fn a_python_without_pip_is_named() {
        // `false` runs and fails, as a Python without its pip module does.
        let err = check_python("false").unwrap_err().to_string();
        assert!(
            err.contains("does not run") && err.contains("install pip"),
            "{err}"
        );
    }

    #[test]
    fn an_incomplete_folder_is_not_taken_for_a_set_up_one() {
        let dir = std::env::temp_dir().join(format!("xtask-mujoco-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        fs::create_dir_all(dir.join("lib")).unwrap();
        assert!(!is_complete(&dir));
        fs::write(dir.join("SETUP_COMPLETE"), stamp()).unwrap();
        // The stamp alone is not enough: the files must be there too.
        assert!(!is_complete(&dir));
        fs::remove_dir_all(&dir).unwrap();
    }
}
