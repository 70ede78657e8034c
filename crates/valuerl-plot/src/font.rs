//! The embedded font: DejaVu Sans (license in `assets/LICENSE-DejaVu.txt`).

use std::path::Path;
use std::sync::OnceLock;

use plotters::style::{register_font, FontStyle};

use crate::PlotError;

/// DejaVuSans.ttf, embedded so that figures render identically on machines without fonts.
static DEJAVU_SANS: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// The family name figures use.
pub(crate) const FAMILY: &str = "sans-serif";

static REGISTERED: OnceLock<bool> = OnceLock::new();

/// Registers DejaVu Sans under the generic families once per process.
pub(crate) fn ensure_font(path: &Path) -> Result<(), PlotError> {
    let ok = *REGISTERED.get_or_init(|| {
        ["sans-serif", "serif", "monospace", "DejaVu Sans"]
            .iter()
            .all(|family| register_font(family, FontStyle::Normal, DEJAVU_SANS).is_ok())
    });
    if ok {
        Ok(())
    } else {
        Err(PlotError::Font {
            path: path.to_path_buf(),
        })
    }
}
