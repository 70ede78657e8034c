//! Inference mode: inside [`inference`], layers use candle's fused kernels (`layer_norm`,
//! `softmax_last_dim`), which compute the same values faster but have no backward pass.
//! Training code never runs inside it; gradients taken of tensors computed inside it would be
//! wrong, which is why the mode is scoped to a closure.

use std::cell::Cell;

thread_local! {
    static INFERENCE: Cell<bool> = const { Cell::new(false) };
}

/// Whether the current thread is inside [`inference`].
pub fn in_inference() -> bool {
    INFERENCE.with(Cell::get)
}

/// Run `f` in inference mode (fused kernels, no gradients), restoring the previous mode after.
pub fn inference<T>(f: impl FnOnce() -> T) -> T {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            INFERENCE.with(|c| c.set(self.0));
        }
    }
    let _restore = Restore(INFERENCE.with(|c| c.replace(true)));
    f()
}
