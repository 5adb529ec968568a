//! Data-parallel training on torch's own c10d: a `TCPStore` for rendezvous
//! and a `ProcessGroupGloo` for collectives (or `ProcessGroupNCCL` when the
//! run is on CUDA and the build carries it, `Backend::for_device`), reached
//! through the small C++
//! shim in csrc/dist_shim.cpp (compiled against libtorch's headers by
//! build.rs). No collective is written here; this module only reads the
//! launcher's environment and wraps the shim's C ABI safely.
//!
//! Environments understood, in order:
//! - torchrun / `egossl launch` (env://): RANK, WORLD_SIZE, LOCAL_RANK,
//!   MASTER_ADDR, MASTER_PORT; with TORCHELASTIC_USE_AGENT_STORE=True the
//!   agent already hosts the store and every rank is a client under the key
//!   prefix `/worker/attempt_{TORCHELASTIC_RESTART_COUNT}`;
//! - SLURM (srun): SLURM_PROCID, SLURM_NTASKS, SLURM_LOCALID, the first host
//!   of SLURM_NODELIST, MASTER_PORT (default 29500).
//!
//! Rank 0 hosts the store otherwise. Collectives time out after
//! EGOSSL_DIST_TIMEOUT_SEC (default 300 s); a dead peer fails them at once.

use std::ffi::{c_char, c_int, c_long, CStr, CString};

use anyhow::{anyhow, bail, Context, Result};
use tch::Tensor;

use crate::objectives::Reduce;

#[repr(C)]
struct RawGroup {
    _private: [u8; 0],
}

extern "C" {
    fn egossl_group_new(
        host: *const c_char,
        port: c_int,
        rank: c_int,
        world: c_int,
        host_store: bool,
        prefix: *const c_char,
        device_host: *const c_char,
        iface: *const c_char,
        timeout_ms: c_long,
        nccl: bool,
        err: *mut c_char,
        err_len: usize,
    ) -> *mut RawGroup;
    fn egossl_group_has_nccl() -> c_int;
    fn egossl_group_allreduce_sum(g: *mut RawGroup, tensors: *const *const torch_sys::C_tensor, n: c_int, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_group_broadcast(g: *mut RawGroup, tensors: *const *const torch_sys::C_tensor, n: c_int, root: c_int, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_group_barrier(g: *mut RawGroup, err: *mut c_char, err_len: usize) -> c_int;
    fn egossl_group_free(g: *mut RawGroup);
}

/// Where this process sits in a multi-process run.
#[derive(Clone, Debug, PartialEq)]
pub struct DistEnv {
    pub rank: usize,
    pub world_size: usize,
    pub local_rank: usize,
    pub master_addr: String,
    pub master_port: u16,
    /// torchrun's agent hosts the store; every rank connects under this prefix.
    pub agent_store_prefix: Option<String>,
}

impl DistEnv {
    /// The launcher's environment; None for a single process (no launcher, or WORLD_SIZE 1).
    pub fn from_env() -> Result<Option<Self>> {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Result<Option<Self>> {
        let num = |k: &str| -> Result<Option<usize>> {
            var(k).map(|v| v.trim().parse::<usize>().with_context(|| format!("{k}=`{v}` is not a number"))).transpose()
        };
        let port = |default: Option<u16>| -> Result<u16> {
            match var("MASTER_PORT") {
                Some(p) => p.trim().parse().with_context(|| format!("MASTER_PORT=`{p}` is not a port")),
                None => default.ok_or_else(|| anyhow!("MASTER_PORT is not set")),
            }
        };
        let env = if let (Some(rank), Some(world)) = (num("RANK")?, num("WORLD_SIZE")?) {
            let agent = var("TORCHELASTIC_USE_AGENT_STORE").is_some_and(|v| v.eq_ignore_ascii_case("true"));
            let attempt = var("TORCHELASTIC_RESTART_COUNT").unwrap_or_else(|| "0".into());
            DistEnv {
                rank,
                world_size: world,
                local_rank: num("LOCAL_RANK")?.unwrap_or(rank),
                master_addr: var("MASTER_ADDR").ok_or_else(|| anyhow!("RANK and WORLD_SIZE are set but MASTER_ADDR is not"))?,
                master_port: port(None)?,
                agent_store_prefix: agent.then(|| format!("/worker/attempt_{attempt}")),
            }
        } else if let (Some(rank), Some(world)) = (num("SLURM_PROCID")?, num("SLURM_NTASKS")?) {
            let nodes = var("SLURM_NODELIST").or_else(|| var("SLURM_JOB_NODELIST")).ok_or_else(|| anyhow!("SLURM_NODELIST is not set"))?;
            DistEnv {
                rank,
                world_size: world,
                local_rank: num("SLURM_LOCALID")?.unwrap_or(0),
                master_addr: var("MASTER_ADDR").unwrap_or_else(|| first_slurm_host(&nodes)),
                master_port: port(Some(29500))?,
                agent_store_prefix: None,
            }
        } else {
            return Ok(None);
        };
        if env.rank >= env.world_size {
            bail!("rank {} is not below the world size {}", env.rank, env.world_size);
        }
        Ok((env.world_size > 1).then_some(env))
    }
}

/// The first host of a SLURM node list: `gpu[03-05,09],cpu1` -> `gpu03`.
pub fn first_slurm_host(list: &str) -> String {
    let first = list.split(',').next().unwrap_or("").trim();
    let Some((prefix, rest)) = first.split_once('[') else { return first.to_owned() };
    let range = rest.trim_end_matches(']').split([',', '-']).next().unwrap_or("");
    format!("{prefix}{range}")
}

/// Which c10d backend carries the collectives.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    Gloo,
    Nccl,
}

impl Backend {
    /// NCCL for CUDA tensors when this build has it (build.rs compiles it
    /// when the wheel carries NCCL's and CUDA's headers), Gloo otherwise.
    pub fn for_device(device: tch::Device) -> Self {
        if device.is_cuda() && nccl_compiled() {
            Backend::Nccl
        } else {
            Backend::Gloo
        }
    }
}

/// Whether this build's c10d shim carries ProcessGroupNCCL.
pub fn nccl_compiled() -> bool {
    // SAFETY: a constant query.
    unsafe { egossl_group_has_nccl() == 1 }
}

/// A c10d process group (Gloo or NCCL) with its store.
pub struct ProcessGroup {
    raw: *mut RawGroup,
    pub rank: usize,
    pub world_size: usize,
    pub backend: Backend,
}

const ERR_LEN: usize = 4096;

fn error_text(buf: &[u8]) -> String {
    CStr::from_bytes_until_nul(buf).map(|c| c.to_string_lossy().into_owned()).unwrap_or_default()
}

impl ProcessGroup {
    /// Rendezvous with the other ranks (blocks until all arrive or the timeout).
    pub fn init(env: &DistEnv, timeout: std::time::Duration, backend: Backend) -> Result<Self> {
        let host = CString::new(env.master_addr.clone())?;
        let prefix = CString::new(env.agent_store_prefix.clone().unwrap_or_default())?;
        let loopback = env.master_addr == "localhost" || env.master_addr.starts_with("127.");
        let device_host = CString::new(if loopback { "127.0.0.1" } else { "" })?;
        let iface = CString::new(std::env::var("GLOO_SOCKET_IFNAME").unwrap_or_default())?;
        let host_store = env.rank == 0 && env.agent_store_prefix.is_none();
        let mut err = vec![0u8; ERR_LEN];
        // SAFETY: every pointer is valid for the call; the shim copies the strings it keeps.
        let raw = unsafe {
            egossl_group_new(
                host.as_ptr(),
                env.master_port as c_int,
                env.rank as c_int,
                env.world_size as c_int,
                host_store,
                prefix.as_ptr(),
                device_host.as_ptr(),
                iface.as_ptr(),
                timeout.as_millis() as c_long,
                backend == Backend::Nccl,
                err.as_mut_ptr() as *mut c_char,
                ERR_LEN,
            )
        };
        if raw.is_null() {
            bail!(
                "rank {}: cannot join the process group at {}:{}: {}",
                env.rank,
                env.master_addr,
                env.master_port,
                error_text(&err)
            );
        }
        Ok(Self { raw, rank: env.rank, world_size: env.world_size, backend })
    }

    fn check(&self, what: &str, rc: c_int, err: &[u8]) -> Result<()> {
        if rc != 0 {
            bail!("rank {}: {what} failed (a peer process died, hung or left): {}", self.rank, error_text(err));
        }
        Ok(())
    }

    /// Sums the tensors in place across ranks (one coalesced collective;
    /// dense, contiguous, one device and dtype).
    pub fn all_reduce_sum(&self, tensors: &[Tensor]) -> Result<()> {
        if tensors.is_empty() {
            return Ok(());
        }
        let ptrs: Vec<*const torch_sys::C_tensor> = tensors.iter().map(|t| t.as_ptr()).collect();
        let mut err = vec![0u8; ERR_LEN];
        // SAFETY: the tensors outlive the blocking call.
        let rc = unsafe { egossl_group_allreduce_sum(self.raw, ptrs.as_ptr(), ptrs.len() as c_int, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
        self.check("all-reduce", rc, &err)
    }

    /// Overwrites every rank's tensors with rank `root`'s, in place.
    pub fn broadcast(&self, tensors: &[Tensor], root: usize) -> Result<()> {
        let ptrs: Vec<*const torch_sys::C_tensor> = tensors.iter().map(|t| t.as_ptr()).collect();
        let mut err = vec![0u8; ERR_LEN];
        // SAFETY: as above.
        let rc = unsafe { egossl_group_broadcast(self.raw, ptrs.as_ptr(), ptrs.len() as c_int, root as c_int, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
        self.check("broadcast", rc, &err)
    }

    pub fn barrier(&self) -> Result<()> {
        let mut err = vec![0u8; ERR_LEN];
        // SAFETY: as above.
        let rc = unsafe { egossl_group_barrier(self.raw, err.as_mut_ptr() as *mut c_char, ERR_LEN) };
        self.check("barrier", rc, &err)
    }

    /// Averages gradients across ranks in buckets of about `bucket_bytes`.
    pub fn average_gradients(&self, grads: &[Tensor], bucket_bytes: usize) -> Result<()> {
        let mut bucket: Vec<Tensor> = Vec::new();
        let mut bytes = 0;
        for g in grads {
            bytes += g.numel() * 4;
            bucket.push(g.shallow_clone());
            if bytes >= bucket_bytes {
                self.all_reduce_sum(&bucket)?;
                bucket.clear();
                bytes = 0;
            }
        }
        self.all_reduce_sum(&bucket)?;
        tch::no_grad(|| {
            for g in grads {
                let _ = g.shallow_clone().g_div_scalar_(self.world_size as f64);
            }
        });
        Ok(())
    }

    /// True on every rank when any rank asks to stop (so all stop at the same step).
    pub fn any(&self, flag: bool) -> Result<bool> {
        let t = Tensor::from_slice(&[flag as i32 as f32]);
        self.all_reduce_sum(std::slice::from_ref(&t))?;
        Ok(t.double_value(&[0]) > 0.0)
    }
}

impl Drop for ProcessGroup {
    fn drop(&mut self) {
        // SAFETY: created by egossl_group_new, freed once.
        unsafe { egossl_group_free(self.raw) }
    }
}

impl Reduce for ProcessGroup {
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let c = t.contiguous();
        ProcessGroup::all_reduce_sum(self, std::slice::from_ref(&c))?;
        if c.data_ptr() != t.data_ptr() {
            tch::no_grad(|| t.copy_(&c));
        }
        Ok(())
    }
    fn world_size(&self) -> usize {
        self.world_size
    }
}

/// `egossl launch --nproc N -- ARGS`: runs N copies of this binary on this
/// machine with torchrun's variables (MASTER_ADDR 127.0.0.1, a free
/// MASTER_PORT unless given, RANK = LOCAL_RANK, WORLD_SIZE, and
/// OMP_NUM_THREADS = cores / N unless set). When one rank
/// fails the others are stopped after `grace`; the error names the rank.
pub fn launch(nproc: usize, args: &[String], port: Option<u16>, grace: std::time::Duration) -> Result<()> {
    if nproc == 0 {
        bail!("--nproc must be at least 1");
    }
    let port = match port {
        Some(p) => p,
        None => std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port(),
    };
    let exe = std::env::current_exe().context("cannot find the egossl binary")?;
    // As torchrun does: split the cores between ranks unless the user chose.
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let threads = std::env::var("OMP_NUM_THREADS").unwrap_or_else(|_| (cores / nproc).max(1).to_string());
    let mut children = Vec::new();
    for rank in 0..nproc {
        let child = std::process::Command::new(&exe)
            .args(args)
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            .env("RANK", rank.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("WORLD_SIZE", nproc.to_string())
            .env("LOCAL_WORLD_SIZE", nproc.to_string())
            .env("OMP_NUM_THREADS", &threads)
            .spawn()
            .with_context(|| format!("cannot start rank {rank}"))?;
        children.push(Some(child));
    }
    let mut failed: Option<(usize, std::process::ExitStatus)> = None;
    let mut failed_at = None;
    while children.iter().any(Option::is_some) {
        for (rank, slot) in children.iter_mut().enumerate() {
            if let Some(status) = slot.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                *slot = None;
                if !status.success() && failed.is_none() {
                    failed = Some((rank, status));
                    failed_at = Some(std::time::Instant::now());
                }
            }
        }
        if failed_at.is_some_and(|t| t.elapsed() > grace) {
            for child in children.iter_mut().flatten() {
                let _ = child.kill();
                let _ = child.wait();
            }
            break;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
    match failed {
        Some((rank, status)) => bail!("rank {rank} of {nproc} failed ({status}); the other ranks were stopped"),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn vars(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let map: std::collections::HashMap<String, String> = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        move |k| map.get(k).cloned()
    }

    #[test]
    fn torchrun_slurm_and_single_process_environments() {
        let torchrun = vars(&[("RANK", "3"), ("WORLD_SIZE", "8"), ("LOCAL_RANK", "1"), ("MASTER_ADDR", "n1"), ("MASTER_PORT", "29400"), ("TORCHELASTIC_USE_AGENT_STORE", "True"), ("TORCHELASTIC_RESTART_COUNT", "2")]);
        let env = DistEnv::from_vars(torchrun).unwrap().unwrap();
        assert_eq!((env.rank, env.world_size, env.local_rank, env.master_port), (3, 8, 1, 29400));
        assert_eq!(env.agent_store_prefix.as_deref(), Some("/worker/attempt_2"));
        let slurm = vars(&[("SLURM_PROCID", "5"), ("SLURM_NTASKS", "16"), ("SLURM_LOCALID", "1"), ("SLURM_NODELIST", "gpu[07-08,11],cpu1")]);
        let env = DistEnv::from_vars(slurm).unwrap().unwrap();
        assert_eq!((env.rank, env.world_size, env.local_rank, env.master_addr.as_str(), env.master_port), (5, 16, 1, "gpu07", 29500));
        assert!(DistEnv::from_vars(vars(&[])).unwrap().is_none());
        assert!(DistEnv::from_vars(vars(&[("RANK", "0"), ("WORLD_SIZE", "1"), ("MASTER_ADDR", "a"), ("MASTER_PORT", "1")])).unwrap().is_none());
        assert!(DistEnv::from_vars(vars(&[("RANK", "2"), ("WORLD_SIZE", "2"), ("MASTER_ADDR", "a"), ("MASTER_PORT", "1")])).is_err());
        assert_eq!(first_slurm_host("node-a"), "node-a");
    }
}
