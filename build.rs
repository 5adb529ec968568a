//! Embeds run-time search paths so the `egossl` binary (and the test
//! binaries) find libtorch without LD_LIBRARY_PATH, keeps libtorch_cuda
//! linked when the wheel carries it, so one build uses a GPU where there is
//! one, and compiles the c10d shim (csrc/dist_shim.cpp), the autocast and multi-tensor shims against libtorch's
//! headers (gloo's own headers are not in the wheel: csrc/gloo_stub). The c10d shim gets
//! ProcessGroupNCCL (`USE_C10D_NCCL`, cfg `egossl_nccl`) when the venv holds NCCL's headers
//! (nvidia-nccl) and CUDA's with their crt and libcu++ parts (nvidia-cuda-runtime,
//! nvidia-cuda-crt, nvidia-cuda-cccl) and libtorch has libtorch_cuda.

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

/// The CUDA and NCCL include folders of the venv's `nvidia/` wheels, when all that
/// ProcessGroupNCCL.hpp needs is there.
fn nccl_includes(lib_dir: &std::path::Path) -> Option<Vec<PathBuf>> {
    // `.deps/libtorch` links into the venv: the wheels sit beside its real path.
    let nvidia = std::fs::canonicalize(lib_dir).ok()?.parent()?.parent()?.join("nvidia");
    for dir in ["nccl/include", "cu13/include"] {
        if nvidia.join(dir).is_dir() {
            println!("cargo:rerun-if-changed={}", nvidia.join(dir).display());
        }
    }
    let cuda = std::fs::read_dir(&nvidia).ok()?.flatten().map(|e| e.path().join("include")).find(|p| p.join("crt/host_config.h").is_file())?;
    let nccl = nvidia.join("nccl/include");
    let ready = lib_dir.join("libtorch_cuda.so").exists() && nccl.join("nccl.h").is_file() && cuda.join("cuda_runtime.h").is_file() && cuda.join("cccl/nv/target").is_file();
    ready.then(|| vec![cuda.clone(), cuda.join("cccl"), nccl])
}

fn compile_dist_shim(lib_dir: &std::path::Path) {
    println!("cargo:rerun-if-changed=csrc");
    println!("cargo::rustc-check-cfg=cfg(egossl_nccl)");
    let include = lib_dir.parent().expect("libtorch/lib has a parent").join("include");
    let shim = |files: &[&str], name: &str, nccl: Option<&[PathBuf]>| {
        let mut build = cc::Build::new();
        build.cpp(true).include("csrc/gloo_stub").include(&include).include(include.join("torch/csrc/api/include"));
        files.iter().for_each(|f| {
            build.file(f);
        });
        if let Some(dirs) = nccl {
            dirs.iter().for_each(|d| {
                build.include(d);
            });
            build.define("USE_C10D_NCCL", None);
        }
        build
            .flag("-std=c++17")
            .define("_GLIBCXX_USE_CXX11_ABI", "1")
            .define("USE_C10D_GLOO", None)
            .define("GLOG_USE_GLOG_EXPORT", None)
            .flag_if_supported("-Wno-unused-parameter")
            .flag_if_supported("-Wno-deprecated-declarations")
            .warnings(false)
            .pic(true)
            .compile(name);
    };
    shim(&["csrc/amp_shim.cpp", "csrc/kernels_shim.cpp"], "egossl_shims", None);
    let nccl = nccl_includes(lib_dir);
    if nccl.is_some() {
        println!("cargo:rustc-cfg=egossl_nccl");
    }
    shim(&["csrc/dist_shim.cpp"], "egossl_dist_shim", nccl.as_deref());
}
