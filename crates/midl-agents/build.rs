//! Gives this package's tests an rpath to the MuJoCo library that mujoco-rs links when a build
//! turns on midl-envs' `mujoco` feature (mujoco-rs emits none), so that the tests walking the
//! registry run the MuJoCo domains without LD_LIBRARY_PATH. Without MuJoCo the path is unused and
//! harmless. `MUJOCO_DYNAMIC_LINK_DIR` comes from the workspace's `.cargo/config.toml`.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
