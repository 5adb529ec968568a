//! Embeds run-time search paths so the `egossl` binary (and the test
//! binaries) find libtorch without LD_LIBRARY_PATH, keeps libtorch_cuda
//! linked when the wheel carries it, so one build uses a GPU where there is
//! one, and compiles the c10d shim (csrc/dist_shim.cpp), the autocast and multi-tensor shims against libtorch's
//! headers (gloo's own headers are not in the wheel: csrc/gloo_stub).

use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    // libmujoco (mujoco-rs links it dynamically from MUJOCO_DYNAMIC_LINK_DIR).
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::fs::canonicalize(&dir).unwrap_or_else(|_| PathBuf::from(&dir));
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    // torch-sys (links = "tch") tells its dependents where libtorch lives.
    let lib_dir = std::env::var("DEP_TCH_LIBTORCH_LIB")
        .map(PathBuf::from)
        .or_else(|_| std::env::var("LIBTORCH").map(|p| PathBuf::from(p).join("lib")));
    let Ok(lib_dir) = lib_dir else {
        println!("cargo:warning=libtorch location unknown: run scripts/bootstrap.sh");
        return;
    };
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    compile_dist_shim(&lib_dir);
    if lib_dir.join("libtorch_cuda.so").exists() {
        // rustc links with --as-needed, which would drop torch_cuda: nothing
        // references it by symbol, yet it registers the CUDA backend on load.
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
    }
}

fn compile_dist_shim(lib_dir: &std::path::Path) {
    println!("cargo:rerun-if-changed=csrc");
    let include = lib_dir.parent().expect("libtorch/lib has a parent").join("include");
    cc::Build::new()
        .cpp(true)
        .file("csrc/dist_shim.cpp")
        .file("csrc/amp_shim.cpp")
        .file("csrc/kernels_shim.cpp")
        .include("csrc/gloo_stub")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++17")
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .define("USE_C10D_GLOO", None)
        .define("GLOG_USE_GLOG_EXPORT", None)
        .flag_if_supported("-Wno-unused-parameter")
        .flag_if_supported("-Wno-deprecated-declarations")
        .warnings(false)
        .pic(true)
        .compile("egossl_dist_shim");
}
