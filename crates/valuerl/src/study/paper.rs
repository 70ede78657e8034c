//! Every number the study quotes from the paper, in one table ([`NUMBERS`]), each with the
//! table, figure or section it comes from. The report prints the paper's figures only from
//! here (the `*_line` functions), and `report.json` carries the table as `paper_numbers`.
//!
//! The paper gives Table 1, Table 2, the 120 h offline gains (introduction), Online-Strict's
//! 46% -> 86% over three rounds (section 4.3) and the one-take runs (appendix A). Figure 5a's
//! per-size values are not in the text: they are the values read from the figure in the
//! project's notes on the paper, and are labelled as such wherever they are printed. The
//! per-round values of Figure 6 are given nowhere in the text, so nothing quotes them.
//!
//! Each entry names where it stands in its source: a piece of text (`anchor`) on the line
//! that holds it, and its position among the numbers that follow that text on the line
//! (`field`). The test `every_number_is_the_papers` checks each entry against the paper's
//! LaTeX and the notes.

use super::config::History;
use serde::Serialize;
use std::fmt::Write as _;
use valuerl_online::OnlineVariant;
use valuerl_policy::Variant;
use valuerl_sim::Task;

/// Where a number is quoted from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Source {
    /// Table 1: value-estimation metrics and downstream success of the history ablation.
    Table1,
    /// The introduction: value-guided pretraining's gain over BC at 120 hours.
    Introduction,
    /// Figure 5a, offline scaling: values read from the figure (the text does not give them),
    /// as recorded in the project's notes on the paper.
    Figure5aAsRead,
    /// Table 2: success after one online round.
    Table2,
    /// Section 4.3's text: Online-Strict on chip insertion over three rounds.
    Section4_3,
    /// Appendix A: the one-take real-world runs.
    AppendixA,
}

impl Source {
    /// How the report names the source.
    pub fn label(self) -> &'static str {
        match self {
            Source::Table1 => "Table 1",
            Source::Introduction => "Introduction",
            Source::Figure5aAsRead => "Figure 5a, values as read from the figure",
            Source::Table2 => "Table 2",
            Source::Section4_3 => "Section 4.3",
            Source::AppendixA => "Appendix A",
        }
    }

    /// Whether the number stands in the paper's text (else in the notes on the paper).
    pub fn in_paper_text(self) -> bool {
        self != Source::Figure5aAsRead
    }
}

/// One of Table 1's five reliability metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Metric {
    /// Midpoint Ordering Rate (%).
    Mor,
    /// Bump Ratio.
    BumpRatio,
    /// Bump Magnitude.
    BumpMagnitude,
    /// Error Sensitivity.
    ErrorSensitivity,
    /// Error Slope.
    ErrorSlope,
}

impl Metric {
    /// Table 1's column order.
    pub const ALL: [Metric; 5] = [
        Metric::Mor,
        Metric::BumpRatio,
        Metric::BumpMagnitude,
        Metric::ErrorSensitivity,
        Metric::ErrorSlope,
    ];
}

/// What a quoted number measures. Success rates are in percent; the one-take counts are
/// episodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum Quantity {
    /// A reliability metric of a history variant's value estimator (Table 1).
    Reliability {
        /// The history variant.
        history: History,
        /// The metric.
        metric: Metric,
    },
    /// Downstream success of the policy trained on a history variant's labels (Table 1).
    HistorySuccess {
        /// The history variant.
        history: History,
        /// The task.
        task: Task,
    },
    /// Offline success of a variant trained on `hours` of mixed-quality data (Figure 5a).
    Offline {
        /// The task.
        task: Task,
        /// The offline variant.
        variant: Variant,
        /// Hours of data.
        hours: u32,
    },
    /// Value-guided pretraining's gain over BC at 120 hours, in points (introduction).
    OfflineGain {
        /// The task.
        task: Task,
    },
    /// Success after one online round (Table 2).
    OnlineRound1 {
        /// The task.
        task: Task,
        /// The online variant.
        variant: OnlineVariant,
    },
    /// VG-Strict's offline success on chip insertion, Online-Strict's round 0 (section 4.3).
    OnlineStart,
    /// Rollouts per online round (section 4.3).
    OnlineRollouts,
    /// Online-Strict's success on chip insertion after three rounds (section 4.3).
    OnlineStrictRound3,
    /// Success rate of a one-take run (appendix A).
    OneTakeSuccess {
        /// The task.
        task: Task,
    },
    /// Successful episodes of a one-take run (appendix A).
    OneTakeSuccesses {
        /// The task.
        task: Task,
    },
    /// Episodes of a one-take run (appendix A).
    OneTakeEpisodes {
        /// The task.
        task: Task,
    },
}

/// A number quoted from the paper (in JSON: its quantity, value, text and source).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(into = "Quoted")]
pub struct PaperNumber {
    /// What it measures.
    pub quantity: Quantity,
    /// The number as the source prints it (`0.073`, `46`).
    pub text: &'static str,
    /// Where it comes from.
    pub source: Source,
    /// Text just before it on its line in the source (see the module documentation).
    pub anchor: &'static str,
    /// Its position among the numbers after `anchor` on that line.
    pub field: usize,
}

/// [`PaperNumber`] as `report.json` holds it.
#[derive(Serialize)]
struct Quoted {
    quantity: Quantity,
    value: f64,
    text: &'static str,
    source: Source,
    source_label: &'static str,
    /// False for values read from a figure.
    in_paper_text: bool,
}

impl From<PaperNumber> for Quoted {
    fn from(n: PaperNumber) -> Quoted {
        Quoted {
            quantity: n.quantity,
            value: n.value(),
            text: n.text,
            source: n.source,
            source_label: n.source.label(),
            in_paper_text: n.source.in_paper_text(),
        }
    }
}

impl PaperNumber {
    /// The number's value.
    pub fn value(&self) -> f64 {
        self.text.parse().unwrap_or(f64::NAN)
    }
}

const CHIP: Task = Task::ChipInsertion;
const BLOCK: Task = Task::BlockDisassembly;

/// A Table 1 row: `[MOR, Bump Ratio, Bump Magnitude, Sensitivity, Slope, chip %, block %]`.
fn table1(history: History, anchor: &'static str, t: [&'static str; 7]) -> [PaperNumber; 7] {
    let at = |quantity: Quantity, field: usize| PaperNumber {
        quantity,
        text: t[field],
        source: Source::Table1,
        anchor,
        field,
    };
    let metric =
        |metric: Metric, field: usize| at(Quantity::Reliability { history, metric }, field);
    let success = |task: Task, field: usize| at(Quantity::HistorySuccess { history, task }, field);
    [
        metric(Metric::Mor, 0),
        metric(Metric::BumpRatio, 1),
        metric(Metric::BumpMagnitude, 2),
        metric(Metric::ErrorSensitivity, 3),
        metric(Metric::ErrorSlope, 4),
        success(CHIP, 5),
        success(BLOCK, 6),
    ]
}

/// A Figure 5a series: one variant's success at 10, 50 and 120 hours.
fn scaling(
    task: Task,
    variant: Variant,
    anchor: &'static str,
    first: usize,
    t: [&'static str; 3],
) -> [PaperNumber; 3] {
    let at = |hours: u32, k: usize| PaperNumber {
        quantity: Quantity::Offline {
            task,
            variant,
            hours,
        },
        text: t[k],
        source: Source::Figure5aAsRead,
        anchor,
        field: first + k,
    };
    [at(10, 0), at(50, 1), at(120, 2)]
}

/// A Table 2 row: one online variant's success after a round, chip and block.
fn table2(variant: OnlineVariant, anchor: &'static str, t: [&'static str; 2]) -> [PaperNumber; 2] {
    let at = |task: Task, k: usize| PaperNumber {
        quantity: Quantity::OnlineRound1 { task, variant },
        text: t[k],
        source: Source::Table2,
        anchor,
        field: k,
    };
    [at(CHIP, 0), at(BLOCK, 1)]
}

/// A number stated in the text.
fn stated(
    quantity: Quantity,
    text: &'static str,
    source: Source,
    anchor: &'static str,
    field: usize,
) -> PaperNumber {
    PaperNumber {
        quantity,
        text,
        source,
        anchor,
        field,
    }
}

/// The Figure 5a line of the notes for chip insertion and the one for block disassembly.
const FIG5_CHIP: &str = "10/50/120 h, chip:";
const FIG5_BLOCK: &str = "block: BC";

fn rows_table1() -> [[PaperNumber; 7]; 3] {
    [
        table1(
            History::None,
            "\\textsc{No History}    &",
            ["95.2", "0.073", "0.74", "35.2", "0.54", "28.0", "44.0"],
        ),
        table1(
            History::Short,
            "\\textsc{Short History} &",
            ["95.6", "0.067", "0.70", "41.1", "0.62", "46.0", "60.0"],
        ),
        table1(
            History::Long,
            "\\textsc{Long History}  &",
            ["95.1", "0.069", "0.66", "35.8", "0.58", "30.0", "42.0"],
        ),
    ]
}

fn rows_figure5() -> [[PaperNumber; 3]; 8] {
    [
        scaling(CHIP, Variant::Bc, FIG5_CHIP, 0, ["4", "22", "20"]),
        scaling(CHIP, Variant::VgSoft, FIG5_CHIP, 3, ["10", "26", "28"]),
        scaling(CHIP, Variant::VgNh, FIG5_CHIP, 6, ["6", "26", "30"]),
        scaling(CHIP, Variant::VgStrict, FIG5_CHIP, 9, ["10", "36", "46"]),
        // The anchor ends in "BC", so the block line's numbers start at BC's.
        scaling(BLOCK, Variant::Bc, FIG5_BLOCK, 0, ["10", "20", "26"]),
        scaling(BLOCK, Variant::VgSoft, FIG5_BLOCK, 3, ["26", "50", "60"]),
        scaling(BLOCK, Variant::VgNh, FIG5_BLOCK, 6, ["16", "34", "50"]),
        scaling(BLOCK, Variant::VgStrict, FIG5_BLOCK, 9, ["20", "32", "40"]),
    ]
}

fn rows_table2() -> [[PaperNumber; 2]; 4] {
    [
        table2(OnlineVariant::Dagger, "\\textsc{DAgger} &", ["20", "66"]),
        table2(
            OnlineVariant::OnlineSoft,
            "\\textsc{online-Soft}",
            ["32", "84"],
        ),
        table2(
            OnlineVariant::OnlineStrict,
            "\\textsc{online-Strict}",
            ["56", "70"],
        ),
        table2(OnlineVariant::OnlineNh, "\\textsc{online-NH}", ["40", "70"]),
    ]
}

/// The introduction's 120 h gains.
const GAIN: &str = "improving offline success rates by";
/// Section 4.3's first paragraph (the start and the rollouts per round).
const START: &str = "offline-RL-pretrained policy, which achieves a";
/// Section 4.3's result.
const RESULT: &str = "improves from 46\\% to";
/// Appendix A's one-take runs.
const ONE_TAKE: &str = "The block-disassembly task achieves an";

fn stated_numbers() -> [PaperNumber; 5] {
    [
        stated(
            Quantity::OfflineGain { task: CHIP },
            "26",
            Source::Introduction,
            GAIN,
            0,
        ),
        stated(
            Quantity::OfflineGain { task: BLOCK },
            "34",
            Source::Introduction,
            GAIN,
            1,
        ),
        stated(Quantity::OnlineStart, "46", Source::Section4_3, START, 0),
        stated(
            Quantity::OnlineRollouts,
            "500",
            Source::Section4_3,
            START,
            1,
        ),
        stated(
            Quantity::OnlineStrictRound3,
            "86",
            Source::Section4_3,
            RESULT,
            0,
        ),
    ]
}

/// Appendix A's one-take run of `task`: success rate, successes and episodes, the first at
/// field `first` after [`ONE_TAKE`].
fn one_take(task: Task, first: usize, t: [&'static str; 3]) -> [PaperNumber; 3] {
    let at = |quantity: Quantity, k: usize| PaperNumber {
        quantity,
        text: t[k],
        source: Source::AppendixA,
        anchor: ONE_TAKE,
        field: first + k,
    };
    [
        at(Quantity::OneTakeSuccess { task }, 0),
        at(Quantity::OneTakeSuccesses { task }, 1),
        at(Quantity::OneTakeEpisodes { task }, 2),
    ]
}

/// Every number the study quotes from the paper.
pub fn numbers() -> &'static [PaperNumber] {
    static NUMBERS: std::sync::LazyLock<Vec<PaperNumber>> = std::sync::LazyLock::new(build);
    &NUMBERS
}

/// The table [`numbers`] returns, built once.
fn build() -> Vec<PaperNumber> {
    let mut out = Vec::new();
    out.extend(rows_table1().into_iter().flatten());
    out.extend(rows_figure5().into_iter().flatten());
    out.extend(rows_table2().into_iter().flatten());
    out.extend(stated_numbers());
    // The appendix names block disassembly's run first.
    out.extend(one_take(BLOCK, 0, ["82.9", "58", "70"]));
    out.extend(one_take(CHIP, 3, ["85.7", "30", "35"]));
    out
}

/// The text of the single number that `quantity` names.
fn text_of(quantity: Quantity) -> Option<&'static str> {
    numbers()
        .iter()
        .find(|n| n.quantity == quantity)
        .map(|n| n.text)
}

/// `text` with a trailing `.0` dropped (`28.0` -> `28`), as the report prints rates.
fn rate(text: &str) -> &str {
    text.strip_suffix(".0").unwrap_or(text)
}

/// The paper's Table 1 for `task`: the five metrics of each history and its downstream
/// success on the task.
pub fn table1_line(task: Task) -> String {
    let mut line = format!(
        "Paper ({}, real robots, {}):",
        Source::Table1.label(),
        task.name()
    );
    for (i, h) in History::ALL.into_iter().enumerate() {
        let metrics: Vec<&str> = Metric::ALL
            .into_iter()
            .filter_map(|metric| text_of(Quantity::Reliability { history: h, metric }))
            .collect();
        let success = text_of(Quantity::HistorySuccess { history: h, task }).unwrap_or("-");
        let sep = if i == 0 { " " } else { "; " };
        let _ = write!(
            line,
            "{sep}{} {}, success {}%",
            h.name(),
            metrics.join(" / "),
            rate(success)
        );
    }
    line.push('.');
    line
}

/// The paper's offline scaling for `task` (Figure 5a as read, and the introduction's gain).
pub fn scaling_line(task: Task) -> String {
    let mut series = Vec::new();
    for v in [
        Variant::Bc,
        Variant::VgSoft,
        Variant::VgNh,
        Variant::VgStrict,
    ] {
        let at: Vec<&str> = [10, 50, 120]
            .into_iter()
            .filter_map(|hours| {
                text_of(Quantity::Offline {
                    task,
                    variant: v,
                    hours,
                })
            })
            .collect();
        series.push(format!("{} {}", v.paper_name(), at.join("/")));
    }
    let gain = text_of(Quantity::OfflineGain { task }).unwrap_or("-");
    format!(
        "Paper ({}; the text gives only the 120 h gain), success % at 10/50/120 h of {}: {}. \
         {}: value-guided pretraining improves offline success over BC by {gain}%.",
        Source::Figure5aAsRead.label(),
        task.name(),
        series.join(", "),
        Source::Introduction.label(),
    )
}

/// The paper's online results for `task` (Table 2; section 4.3 for chip insertion) and its
/// one-take run (appendix A).
pub fn online_line(task: Task) -> String {
    let round1: Vec<String> = [
        OnlineVariant::Dagger,
        OnlineVariant::OnlineSoft,
        OnlineVariant::OnlineStrict,
        OnlineVariant::OnlineNh,
    ]
    .into_iter()
    .filter_map(|v| {
        text_of(Quantity::OnlineRound1 { task, variant: v }).map(|t| format!("{} {t}%", v.name()))
    })
    .collect();
    let mut line = format!(
        "Paper ({}, {}, after one round): {}.",
        Source::Table2.label(),
        task.name(),
        round1.join(", ")
    );
    // Section 4.3 reports chip insertion only.
    let section4_3 = (
        text_of(Quantity::OnlineStart),
        text_of(Quantity::OnlineRollouts),
        text_of(Quantity::OnlineStrictRound3),
    );
    if let (CHIP, (Some(start), Some(rollouts), Some(end))) = (task, section4_3) {
        let _ = write!(
            line,
            " {}: online-strict {start}% -> {end}% over three rounds of {rollouts} rollouts \
             (the per-round values of Figure 6 are not given).",
            Source::Section4_3.label()
        );
    }
    if let (Some(r), Some(s), Some(n)) = (
        text_of(Quantity::OneTakeSuccess { task }),
        text_of(Quantity::OneTakeSuccesses { task }),
        text_of(Quantity::OneTakeEpisodes { task }),
    ) {
        let _ = write!(
            line,
            " {}: one-take run {r}% ({s}/{n}).",
            Source::AppendixA.label()
        );
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    impl Quantity {
        /// The task the number belongs to (none for Table 1's metrics, which the paper gives once
        /// for both tasks).
        fn task(self) -> Option<Task> {
            match self {
                Quantity::Reliability { .. } => None,
                Quantity::HistorySuccess { task, .. }
                | Quantity::Offline { task, .. }
                | Quantity::OfflineGain { task }
                | Quantity::OnlineRound1 { task, .. }
                | Quantity::OneTakeSuccess { task }
                | Quantity::OneTakeSuccesses { task }
                | Quantity::OneTakeEpisodes { task } => Some(task),
                Quantity::OnlineStart | Quantity::OnlineRollouts | Quantity::OnlineStrictRound3 => {
                    Some(Task::ChipInsertion)
                }
            }
        }
    }

    /// The numbers in `line` after `anchor`, in order (`-` is never a sign in the sources).
    fn numbers_after(line: &str, anchor: &str) -> Vec<f64> {
        let Some(at) = line.find(anchor) else {
            return Vec::new();
        };
        let rest = &line[at + anchor.len()..];
        let mut out = Vec::new();
        let mut cur = String::new();
        for c in rest.chars().chain(std::iter::once(' ')) {
            if c.is_ascii_digit() || (c == '.' && !cur.is_empty() && !cur.contains('.')) {
                cur.push(c);
            } else if !cur.is_empty() {
                out.push(cur.trim_end_matches('.').parse().unwrap());
                cur.clear();
            }
        }
        out
    }

    /// The line of `text` holding `anchor`, which must be on exactly one line.
    fn line_of<'a>(text: &'a str, anchor: &str, what: &str) -> &'a str {
        let lines: Vec<&str> = text.lines().filter(|l| l.contains(anchor)).collect();
        assert_eq!(
            lines.len(),
            1,
            "{what}: {anchor:?} is on {} lines",
            lines.len()
        );
        lines[0]
    }

    /// The folder with `paper/robo-valuerl.tex` and `notes/paper-and-reference-code.md`:
    /// `VALUERL_PAPER_DIR`, else the workspace's sibling `shared/` when it is there.
    fn paper_dir() -> Option<PathBuf> {
        if let Ok(d) = std::env::var("VALUERL_PAPER_DIR") {
            return Some(PathBuf::from(d));
        }
        let sibling = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared");
        sibling
            .join("paper/robo-valuerl.tex")
            .exists()
            .then_some(sibling)
    }

    /// Each entry is the number at its place in the paper's LaTeX (or, for Figure 5a, in the
    /// notes on the paper). Gated on the paper's presence: set `VALUERL_PAPER_DIR` to the
    /// folder holding `paper/` and `notes/` (found by itself beside a checkout with `shared/`).
    #[test]
    fn every_number_is_the_papers() {
        let Some(dir) = paper_dir() else {
            eprintln!("every_number_is_the_papers: not run; set VALUERL_PAPER_DIR to the folder with paper/robo-valuerl.tex and notes/paper-and-reference-code.md");
            return;
        };
        let tex = std::fs::read_to_string(dir.join("paper/robo-valuerl.tex")).unwrap();
        let notes = std::fs::read_to_string(dir.join("notes/paper-and-reference-code.md")).unwrap();
        for n in numbers() {
            let (src, what) = if n.source.in_paper_text() {
                (&tex, "paper")
            } else {
                (&notes, "notes")
            };
            let found = numbers_after(line_of(src, n.anchor, what), n.anchor);
            assert_eq!(
                found.get(n.field).copied(),
                Some(n.value()),
                "{:?} ({}): {} not at field {} after {:?} (found {found:?})",
                n.quantity,
                n.source.label(),
                n.text,
                n.field,
                n.anchor
            );
        }
    }

    /// Each quantity is quoted once, and the report's lines print every number.
    #[test]
    fn the_report_prints_every_number_once() {
        let all = numbers();
        for (i, a) in all.iter().enumerate() {
            assert!(a.value().is_finite(), "{a:?}");
            assert!(
                all[i + 1..].iter().all(|b| b.quantity != a.quantity),
                "{:?} twice",
                a.quantity
            );
        }
        for task in Task::ALL {
            let lines = [table1_line(task), scaling_line(task), online_line(task)].join("\n");
            for n in all
                .iter()
                .filter(|n| n.quantity.task().is_none_or(|t| t == task))
            {
                assert!(
                    lines.contains(rate(n.text)),
                    "{task:?}: {:?} missing from\n{lines}",
                    n
                );
            }
        }
        assert!(online_line(CHIP).contains("46% -> 86% over three rounds of 500 rollouts"));
        assert!(table1_line(BLOCK).contains("short 95.6 / 0.067 / 0.70 / 41.1 / 0.62, success 60%"));
        assert!(scaling_line(BLOCK).contains("VG-Soft 26/50/60"));
        assert!(online_line(BLOCK).contains("online-soft 84%"));
        assert!(!online_line(BLOCK).contains("Section 4.3"));
    }

    /// `numbers_after` reads LaTeX cells and slashed series.
    #[test]
    fn numbers_after_reads_cells_and_series() {
        let row = r"\textsc{Short History} & \textbf{95.6} & 0.70 & \textbf{46.0\%} \\";
        assert_eq!(
            numbers_after(row, r"\textsc{Short History}"),
            vec![95.6, 0.70, 46.0]
        );
        assert_eq!(
            numbers_after("chip: BC 4/22/20, VG-NH 6.", "chip:"),
            vec![4.0, 22.0, 20.0, 6.0]
        );
    }
}
