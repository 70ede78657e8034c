//! A process-wide pool of `f32` work buffers for the whole-block kernels
//! ([`super::FusedBlock`], [`super::EncoderInference`], [`super::block_train`]).
//!
//! Why: a ViT block over a 16-row annotation block needs five buffers of 2-8 MB. Freshly
//! allocated each call, every one of them is new pages from the OS (mimalloc returns freed
//! huge blocks to the OS after 10 ms), which the kernel zeroes on first touch: measured with
//! `perf` on `value_profile`, page clearing was 9-25 % of an annotation forward. Buffers
//! taken from this pool are reused instead.
//!
//! The pool holds at most [`MAX_POOLED`] buffers and [`MAX_POOLED_BYTES`] in all; a buffer
//! given back beyond that is freed. Contents are never read before being written (see
//! [`Scratch::for_overwrite`]), so reuse cannot change a result.

use std::ops::{Deref, DerefMut};
use std::sync::Mutex;

/// Most buffers kept for reuse.
pub(crate) const MAX_POOLED: usize = 16;
/// Most bytes kept for reuse.
pub(crate) const MAX_POOLED_BYTES: usize = 256 << 20;

static POOL: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

/// A work buffer of the pool, given back when dropped.
pub(crate) struct Scratch {
    buf: Vec<f32>,
}

impl Scratch {
    /// `len` values whose contents are unspecified (whatever an earlier user left): the
    /// caller writes every element before it reads it. The smallest pooled buffer that
    /// holds `len` values is reused; if none does, a new one is allocated.
    pub(crate) fn for_overwrite(len: usize) -> Self {
        let reused = POOL.lock().ok().and_then(|mut pool| {
            let best = pool
                .iter()
                .enumerate()
                .filter(|(_, v)| v.capacity() >= len)
                .min_by_key(|(_, v)| v.capacity())
                .map(|(i, _)| i)?;
            Some(pool.swap_remove(best))
        });
        let buf = match reused {
            Some(mut v) => {
                // Initialised values either way (stale ones are overwritten by the caller).
                if v.len() >= len {
                    v.truncate(len);
                } else {
                    v.resize(len, 0.0);
                }
                v
            }
            None => vec![0f32; len],
        };
        Scratch { buf }
    }
}

impl Deref for Scratch {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        &self.buf
    }
}

impl DerefMut for Scratch {
    fn deref_mut(&mut self) -> &mut [f32] {
        &mut self.buf
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let buf = std::mem::take(&mut self.buf);
        if buf.capacity() == 0 {
            return;
        }
        if let Ok(mut pool) = POOL.lock() {
            let bytes: usize = pool.iter().map(|v| v.capacity() * 4).sum();
            if pool.len() < MAX_POOLED && bytes + buf.capacity() * 4 <= MAX_POOLED_BYTES {
                pool.push(buf);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn buffers_are_reused_and_the_pool_is_bounded() {
        // Other tests use the pool concurrently, so only check what holds regardless.
        let mut a = Scratch::for_overwrite(1000);
        assert_eq!(a.len(), 1000);
        a.iter_mut().for_each(|v| *v = 7.0);
        drop(a);
        // A shorter or longer request gets exactly its length, whichever buffer it reuses.
        let b = Scratch::for_overwrite(10);
        assert_eq!(b.len(), 10);
        let c = Scratch::for_overwrite(5000);
        assert_eq!(c.len(), 5000);
        drop((b, c));
        let held: Vec<Scratch> = (0..MAX_POOLED + 4)
            .map(|i| Scratch::for_overwrite(64 + i))
            .collect();
        drop(held);
        let pool = POOL.lock().unwrap();
        assert!(pool.len() <= MAX_POOLED);
        assert!(pool.iter().map(|v| v.capacity() * 4).sum::<usize>() <= MAX_POOLED_BYTES);
    }
}
