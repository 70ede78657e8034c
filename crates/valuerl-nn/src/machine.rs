//! What decides the rounding of this machine's float results: the CPU, the matrix-multiply
//! microkernels the `gemm` crate picks for it at run time, and the cache sizes its blocking
//! is derived from.
//!
//! Everything else the project computes rounds the same on every CPU (the fused kernels fix
//! their reduction order, see [`crate::kernels`]); `gemm` does not: an AVX-512 and an AVX2
//! machine sum a dot product in different orders, and different cache sizes split the
//! inner dimension into different blocks. So outputs are byte-identical on the same CPU
//! family and cache layout, and at best statistically equivalent across them (the default
//! study's policy recipe is not yet even that: docs/policy.md). Reports record a
//! [`Machine`] so a reader can tell which case two runs are in.

use serde::{Deserialize, Serialize};

/// The CPU and matmul path results were computed with.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Machine {
    /// The CPU model as the operating system names it (`model name` of `/proc/cpuinfo` on
    /// Linux), or the architecture when it is not available.
    pub cpu: String,
    /// Logical CPUs available to the process.
    pub threads: usize,
    /// The `gemm` microkernel family in use: `avx512f`, `fma` (AVX2 + FMA), `neon` or
    /// `scalar`, chosen as `gemm` chooses it.
    pub gemm_kernel: String,
    /// L1, L2 and L3 data-cache sizes in bytes as `gemm` reads them (its blocking sizes
    /// follow from these).
    pub cache_bytes: [usize; 3],
}

impl Machine {
    /// This machine.
    pub fn current() -> Self {
        let caches = &*gemm_common::cache::CACHE_INFO;
        Machine {
            cpu: cpu_model().unwrap_or_else(|| std::env::consts::ARCH.to_string()),
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            gemm_kernel: gemm_kernel().to_string(),
            cache_bytes: [
                caches[0].cache_bytes,
                caches[1].cache_bytes,
                caches[2].cache_bytes,
            ],
        }
    }

    /// Whether results of `self` and `other` round alike (same microkernels and blocking;
    /// the CPU name itself does not enter the arithmetic).
    pub fn rounds_like(&self, other: &Machine) -> bool {
        self.gemm_kernel == other.gemm_kernel && self.cache_bytes == other.cache_bytes
    }
}

impl std::fmt::Display for Machine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let kib = |b: usize| b / 1024;
        write!(
            f,
            "{} ({} threads; gemm {} kernels, caches {} / {} / {} KiB)",
            self.cpu,
            self.threads,
            self.gemm_kernel,
            kib(self.cache_bytes[0]),
            kib(self.cache_bytes[1]),
            kib(self.cache_bytes[2])
        )
    }
}

/// The microkernel family `gemm` 0.19 dispatches to (its `init_gemm_fn`): AVX-512F when the
/// CPU has it and this build has the `avx512` feature (`gemm`'s `x86-v4`), else FMA, else
/// scalar on x86; NEON or scalar on AArch64.
fn gemm_kernel() -> &'static str {
    #[cfg(any(target_arch = "x86", target_arch = "x86_64"))]
    {
        if cfg!(feature = "avx512") && std::arch::is_x86_feature_detected!("avx512f") {
            "avx512f"
        } else if std::arch::is_x86_feature_detected!("fma") {
            "fma"
        } else {
            "scalar"
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        if std::arch::is_aarch64_feature_detected!("neon") {
            "neon"
        } else {
            "scalar"
        }
    }
    #[cfg(not(any(target_arch = "x86", target_arch = "x86_64", target_arch = "aarch64")))]
    {
        "scalar"
    }
}

/// `model name` from `/proc/cpuinfo` (Linux); `None` elsewhere or when absent.
fn cpu_model() -> Option<String> {
    let text = std::fs::read_to_string("/proc/cpuinfo").ok()?;
    text.lines()
        .find_map(|l| {
            let (k, v) = l.split_once(':')?;
            (k.trim() == "model name").then(|| v.trim().to_string())
        })
        .filter(|s| !s.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn current_machine_is_described() {
        let m = Machine::current();
        assert!(!m.cpu.is_empty());
        assert!(m.threads >= 1);
        assert!(["avx512f", "fma", "neon", "scalar"].contains(&m.gemm_kernel.as_str()));
        assert!(m.rounds_like(&m));
        let mut other = m.clone();
        other.cpu = "another name".into();
        assert!(
            m.rounds_like(&other),
            "the name alone does not change rounding"
        );
        other.gemm_kernel = "scalar-test".into();
        assert!(!m.rounds_like(&other));
        assert!(m.to_string().contains("gemm"));
    }
}
