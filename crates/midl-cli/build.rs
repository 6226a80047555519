//! Gives the `midl` binary and its tests an rpath to the MuJoCo library that mujoco-rs links
//! (mujoco-rs emits none), so they run without LD_LIBRARY_PATH. It is emitted whether or not
//! this package's `mujoco` feature is on, because `--features midl-envs/mujoco` on a workspace
//! build links MuJoCo into the binary too; without MuJoCo the path is unused and harmless.
//! `MUJOCO_DYNAMIC_LINK_DIR` comes from the workspace's `.cargo/config.toml`.

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{dir}");
    }
}
