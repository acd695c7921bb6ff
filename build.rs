//! Build script: makes every mcr binary (and test binary) find libtorch and libmujoco without
//! LD_LIBRARY_PATH: in this machine's cache where it has one, else beside an install.
//!
//! torch-sys exports the libtorch library folder as `DEP_TCH_LIBTORCH_LIB` (it `links = "tch"`).
//! We add it as an rpath, and force-link `libtorch_cuda` when the wheel ships it: nothing in
//! mcr references a CUDA symbol directly, so `--as-needed` would otherwise drop the CUDA backend
//! and `tch::Cuda::is_available()` would be false even on a GPU robot PC.
use std::path::Path;

fn main() {
    // mujoco-rs links libmujoco from this folder (set in .cargo/config.toml) but adds no rpath.
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{dir}");
    }
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report a libtorch folder; binaries will need LD_LIBRARY_PATH");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
    // Then an install's own copies (scripts/install.sh: <prefix>/bin/mcr beside <prefix>/lib/),
    // so a copied install runs where this machine's cache does not exist.
    println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib/torch/lib:$ORIGIN/../lib/mujoco");
    if Path::new(&lib_dir).join("libtorch_cuda.so").exists() {
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
}
