//! Pieces every subcommand shares: progress bars and JSON config overrides.

use anyhow::{Context, Result};
use indicatif::{MultiProgress, ProgressBar, ProgressStyle};
use serde::{de::DeserializeOwned, Serialize};
use std::path::Path;
use std::sync::OnceLock;

/// Every progress bar of the process draws through this one, so that bars of work running
/// at once (`valuerl run --jobs`) stack instead of overwriting each other.
fn multi() -> &'static MultiProgress {
    static MULTI: OnceLock<MultiProgress> = OnceLock::new();
    MULTI.get_or_init(MultiProgress::new)
}

/// Print a line to stderr above the progress bars (plainly when stderr is not a terminal).
pub fn note(line: impl AsRef<str>) {
    let m = multi();
    if m.is_hidden() || m.println(line.as_ref()).is_err() {
        eprintln!("{}", line.as_ref());
    }
}

/// A progress bar with position, rate and ETA.
pub fn bar(len: u64, what: &str) -> ProgressBar {
    let b = multi().add(ProgressBar::new(len));
    b.set_style(
        ProgressStyle::with_template(&format!(
            "{{spinner}} {what} [{{bar:30}}] {{pos}}/{{len}} ({{per_sec}}, ETA {{eta}}) {{msg}}"
        ))
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b
}

/// `cfg` with the fields of the JSON file at `path` (any subset) overriding its own
/// ([`valuerl_core::config::with_overrides`]); errors name the file.
pub fn with_json_override<T: Serialize + DeserializeOwned>(cfg: T, path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let over: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}", path.display()))?;
    valuerl_core::config::with_overrides(&cfg, &over).with_context(|| format!("{}", path.display()))
}

/// Where a command finds each episode's success in a dataset that valuerl did not write.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct SuccessArgs {
    /// A per-frame column that is true (non-zero) on the frames where the task succeeded.
    /// Without it, success comes from valuerl/success, then next.success (any frame), then
    /// the last frame's next.reward > 0; given, it wins over them.
    #[arg(long, value_name = "COLUMN")]
    pub success_column: Option<String>,
}

impl SuccessArgs {
    /// The options to open a dataset with.
    pub fn options(&self) -> valuerl_data::OpenOptions {
        valuerl_data::OpenOptions {
            success_column: self.success_column.clone(),
        }
    }

    /// Open the dataset at `dir` with these options.
    pub fn open(&self, dir: &Path) -> Result<valuerl_data::Dataset> {
        Ok(valuerl_data::Dataset::open_with(dir, &self.options())?)
    }
}
