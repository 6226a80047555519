//! Gives this package's tests and examples an rpath to the MuJoCo library that mujoco-rs links
//! under the `mujoco` feature (mujoco-rs emits none), so they run without LD_LIBRARY_PATH.
//! `MUJOCO_DYNAMIC_LINK_DIR` comes from the workspace's `.cargo/config.toml`; without the
//! feature the rpath points at a folder nothing uses, which is harmless.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
