//! Embeds run-time search paths so the `egossl` binary (and the test
//! binaries) find libtorch without LD_LIBRARY_PATH, and keeps libtorch_cuda
//! linked when the wheel carries it, so one build uses a GPU where there is one.

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    // torch-sys (links = "tch") tells its dependents where libtorch lives.
    let lib_dir = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .map(PathBuf::from)
        .or_else(|_| std::env::var("LIBTORCH").map(|p| PathBuf::from(p).join("lib")));
    let Ok(lib_dir) = lib_dir else {
        println!("cargo:warning=libtorch location unknown: run scripts/bootstrap.sh");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    if lib_dir.join("libtorch_cuda.so").exists() {
        // rustc links with --as-needed, which would drop torch_cuda: nothing
        // references it by symbol, yet it registers the CUDA backend on load.
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}
