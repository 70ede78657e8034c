//! Windows in seconds: the paper and the authors' release give every window (look-ahead `D`,
//! intervention windows, run lengths, smoothing windows) in frames at 30 Hz. A dataset
//! recorded at another rate takes the same durations in its own frames: [`frames_at`] and
//! [`odd_window_at`] convert a 30 Hz frame count with the dataset's [`Fps`].

/// The frame rate at which the paper and the release give windows (frames per second).
pub const REFERENCE_FPS: f64 = 30.0;

/// Highest frame rate [`Fps::new`] accepts.
const MAX_FPS: f64 = 10_000.0;

/// A validated frame rate in frames per second: finite, positive and at most 10 000.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
pub struct Fps(f64);

impl Fps {
    /// The reference rate, [`REFERENCE_FPS`] (30 Hz): converting at it changes nothing.
    pub const REFERENCE: Fps = Fps(REFERENCE_FPS);

    /// `fps` if it is finite, greater than 0 and at most 10 000; `None` otherwise.
    pub fn new(fps: f64) -> Option<Fps> {
        (fps.is_finite() && fps > 0.0 && fps <= MAX_FPS).then_some(Fps(fps))
    }

    /// The rate in frames per second.
    pub fn get(self) -> f64 {
        self.0
    }
}

/// The frame count at `fps` that lasts as long as `reference_frames` frames at 30 Hz:
/// `round(reference_frames * fps / 30)`, halves rounded away from zero, and at least 1 when
/// `reference_frames >= 1` (0 stays 0). At 30 Hz it returns `reference_frames` unchanged.
pub fn frames_at(reference_frames: usize, fps: Fps) -> usize {
    if reference_frames == 0 {
        return 0;
    }
    // `as` saturates: a count too large for usize stays usize::MAX.
    let frames = (reference_frames as f64 * fps.get() / REFERENCE_FPS).round() as usize;
    frames.max(1)
}

/// A smoothing window (odd, longer than a polynomial of degree `order`) at `fps` for a
/// window of `reference_window` frames at 30 Hz: [`frames_at`], rounded up to the next odd
/// number, and at least the smallest odd number `>= order + 2`. At 30 Hz an odd window of at
/// least `order + 2` frames is returned unchanged.
pub fn odd_window_at(reference_window: usize, fps: Fps, order: usize) -> usize {
    odd_at_least(frames_at(reference_window, fps)).max(odd_at_least(order.saturating_add(2)))
}

/// The smallest odd number `>= n` (`usize::MAX` is odd).
fn odd_at_least(n: usize) -> usize {
    if n.is_multiple_of(2) {
        n.saturating_add(1)
    } else {
        n
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn hz(f: f64) -> Fps {
        Fps::new(f).unwrap()
    }

    #[test]
    fn fps_accepts_only_finite_positive_rates_up_to_10000() {
        assert_eq!(Fps::new(10.0).map(Fps::get), Some(10.0));
        assert_eq!(Fps::new(10_000.0).map(Fps::get), Some(10_000.0));
        assert_eq!(Fps::REFERENCE.get(), REFERENCE_FPS);
        for bad in [
            0.0,
            -1.0,
            10_000.5,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ] {
            assert_eq!(Fps::new(bad), None, "{bad}");
        }
    }

    #[test]
    fn at_30_hz_every_window_is_unchanged() {
        let r = Fps::REFERENCE;
        for n in [0, 1, 10, 20, 30, 50, 60, 5000] {
            assert_eq!(frames_at(n, r), n);
        }
        assert_eq!(odd_window_at(21, r, 3), 21);
        assert_eq!(odd_window_at(5, r, 3), 5);
    }

    #[test]
    fn at_10_hz_windows_last_as_long() {
        let f = hz(10.0);
        assert_eq!(frames_at(20, f), 7);
        assert_eq!(frames_at(60, f), 20);
        assert_eq!(frames_at(50, f), 17);
        assert_eq!(frames_at(10, f), 3);
        assert_eq!(frames_at(30, f), 10);
        assert_eq!(frames_at(0, f), 0);
        // 1 / 3 frame rounds to 0 but a window never vanishes.
        assert_eq!(frames_at(1, f), 1);
        assert_eq!(odd_window_at(21, f, 3), 7);
        assert_eq!(odd_window_at(5, f, 3), 5);
        assert_eq!(odd_window_at(0, f, 2), 5);
    }

    #[test]
    fn halves_round_away_from_zero_and_windows_round_up_to_odd() {
        assert_eq!(frames_at(3, hz(15.0)), 2);
        assert_eq!(frames_at(21, hz(15.0)), 11);
        assert_eq!(odd_window_at(21, hz(15.0), 3), 11);
        assert_eq!(odd_window_at(20, hz(15.0), 3), 11);
        assert_eq!(odd_window_at(21, hz(60.0), 3), 43);
        assert_eq!(frames_at(usize::MAX, hz(10_000.0)), usize::MAX);
        assert_eq!(odd_window_at(1, hz(10.0), usize::MAX), usize::MAX);
    }
}
