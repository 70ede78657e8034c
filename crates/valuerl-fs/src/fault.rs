//! Fault injection for the kill tests: `VALUERL_FAULT_AFTER_OPS=N` aborts the process just
//! before its N-th durable operation.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

static OPS: AtomicU64 = AtomicU64::new(0);

fn limit() -> Option<u64> {
    static LIMIT: OnceLock<Option<u64>> = OnceLock::new();
    *LIMIT.get_or_init(|| {
        std::env::var("VALUERL_FAULT_AFTER_OPS")
            .ok()
            .and_then(|v| v.trim().parse::<u64>().ok())
            .filter(|&n| n > 0)
    })
}

/// Counts one durable operation; aborts the process (as a kill would, without unwinding or
/// cleanup) when it is the one `VALUERL_FAULT_AFTER_OPS` names.
pub(crate) fn point() {
    if let Some(n) = limit() {
        let k = OPS.fetch_add(1, Ordering::SeqCst) + 1;
        if k >= n {
            eprintln!("valuerl-fs: fault injection: aborting before durable operation {k}");
            std::process::abort();
        }
    }
}
