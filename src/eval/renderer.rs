//! One offscreen renderer (an EGL context, its pbuffer and MuJoCo's GPU
//! copy of the scene) per thread, scene and frame size, shared by every
//! `Kitchen` made on that thread. A Kitchen holds its thread's renderer
//! behind an `Rc`, so it can never leave the thread (docs/EVAL.md, "Rendering").
//!
//! Why: with a renderer per Kitchen, each rollout lane had its own context,
//! every render switched the thread's current context, and each dropped
//! Kitchen destroyed its context while it was still current: EGL only marks
//! such a context for deletion, and mujoco-rs never releases it, so it was
//! torn down later, inside whichever make-current came next on that thread,
//! or never (a thread that ended with it current left it to the EGL
//! library's thread-exit cleanup). Here a thread makes each context once,
//! keeps it current for its whole life and renders every lane with it;
//! at thread exit the renderer is freed with its context current, then the
//! thread releases it (`eglReleaseThread`), so EGL destroys it then, on its
//! own thread, with nothing else bound.

use std::cell::RefCell;
use std::path::{Path, PathBuf};
use std::rc::Rc;

use anyhow::{anyhow, Result};
use mujoco_rs::prelude::MjModel;
use mujoco_rs::renderer::MjRenderer;

/// A renderer owned by its thread's table; freed, then released, at thread exit.
pub struct ThreadRenderer {
    renderer: Option<MjRenderer>,
}

impl ThreadRenderer {
    pub fn get(&mut self) -> &mut MjRenderer {
        self.renderer.as_mut().expect("a renderer is only taken when its thread ends")
    }
}

impl Drop for ThreadRenderer {
    fn drop(&mut self) {
        // mujoco-rs makes the context current, frees MuJoCo's GPU objects in it, then asks EGL to destroy it.
        drop(self.renderer.take());
        release_thread();
    }
}

/// A thread's renderer, shared by the Kitchens of that thread.
pub type Shared = Rc<RefCell<ThreadRenderer>>;

type Key = (PathBuf, u32, u32);

thread_local! {
    static RENDERERS: RefCell<Vec<(Key, Shared)>> = const { RefCell::new(Vec::new()) };
}

/// This thread's renderer for scene `xml` at `width` x `height`, made on first use from `model`.
pub fn for_this_thread(xml: &Path, model: &MjModel, width: u32, height: u32) -> Result<Shared> {
    let key: Key = (xml.to_owned(), width, height);
    RENDERERS.with(|table| {
        if let Some((_, shared)) = table.borrow().iter().find(|(k, _)| *k == key) {
            return Ok(shared.clone());
        }
        let renderer = MjRenderer::builder().width(width).height(height).build(model).map_err(|e| anyhow!("cannot create the offscreen renderer (EGL): {e:?}"))?;
        let shared = Rc::new(RefCell::new(ThreadRenderer { renderer: Some(renderer) }));
        table.borrow_mut().push((key, shared.clone()));
        Ok(shared)
    })
}

/// Renderers this thread has made (one per scene and frame size, whatever the number of Kitchens).
pub fn count_on_this_thread() -> usize {
    RENDERERS.with(|table| table.borrow().len())
}

/// `eglReleaseThread` through the EGL library glutin loaded: unbinds this
/// thread's current context, so a context marked for deletion is destroyed
/// now, and drops the thread's EGL state.
fn release_thread() {
    type ReleaseThread = unsafe extern "C" fn() -> u32;
    // SAFETY: looks up a symbol of an already loaded library (RTLD_NOLOAD) and
    // calls it with its C signature; it takes no arguments and only touches this thread's EGL state.
    unsafe {
        let lib = libc::dlopen(c"libEGL.so.1".as_ptr(), libc::RTLD_NOW | libc::RTLD_NOLOAD);
        if lib.is_null() {
            return;
        }
        let symbol = libc::dlsym(lib, c"eglReleaseThread".as_ptr());
        if !symbol.is_null() {
            let release: ReleaseThread = std::mem::transmute(symbol);
            release();
        }
        libc::dlclose(lib);
    }
}
