//! The study report (`report/report.md`, `report/report.json`, PNG plots) from a run's
//! results: the paper's Table 1 / Figure 5 / Table 2 analogues with 95% intervals (Wilson for
//! one seed, the pooled seeds' bootstrap for several: `pool.rs`), a verdict per finding
//! computed from the intervals (never tuned), and the time per stage.

use super::config::{strict_policy_of, History, IMAGE_ONLY};
use super::pool::Pooled;
use super::results::{LabelRow, StageOperatorRow, StudyResults};
use super::verdict::{Finding, Judged, MetricCi, Verdict};
use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

/// `rate% [lo, hi] (successes/episodes)`.
fn success_cell(rate: f64, ci: (f64, f64), successes: usize, episodes: usize) -> String {
    format!(
        "{:.0}% [{:.0}, {:.0}] ({successes}/{episodes})",
        100.0 * rate,
        100.0 * ci.0,
        100.0 * ci.1,
    )
}

/// A pooled success cell: as [`success_cell`] for one seed; with several, the per-seed rates
/// follow the counts (`(72/600; seeds 0/1/2: 11/14/9%)`).
fn pct(p: &Pooled) -> String {
    let cell = success_cell(p.rate, p.ci, p.successes, p.episodes);
    if !p.seeded() {
        return cell;
    }
    let rates: Vec<String> = p
        .per_seed
        .iter()
        .map(|(_, r)| format!("{:.0}", 100.0 * r))
        .collect();
    format!(
        "{}; seeds {}: {}%)",
        cell.trim_end_matches(')'),
        seed_list(&p.seeds()),
        rates.join("/")
    )
}

/// The header and separator rows of a table with one column per dataset size.
fn size_header(episodes: &[usize]) -> String {
    let mut head = "| variant |".to_string();
    let mut sep = "| --- |".to_string();
    for n in episodes {
        let _ = write!(head, " {n} episodes |");
        sep.push_str(" --- |");
    }
    format!("{head}\n{sep}")
}

/// Mean furthest stage over a subject's episodes with its 95% interval.
fn progress(p: &Pooled) -> String {
    progress_cell(p.subgoals_ci())
}

/// Subgoals completed `mean [lo, hi]`.
fn progress_cell(p: Option<(f64, (f64, f64))>) -> String {
    match p {
        Some((m, (lo, hi))) => format!("{m:.2} [{lo:.2}, {hi:.2}]"),
        None => "-".into(),
    }
}

/// Subgoals completed: `(mean, 95% interval, variance of the mean)`.
type Subgoals = Option<(f64, (f64, f64), f64)>;

/// The secondary verdict of a finding, on subgoals completed (the difference's interval, as
/// for success), with both cells.
fn progress_verdict(a: Subgoals, b: Subgoals) -> String {
    match (a, b) {
        (Some((ma, ia, va)), Some((mb, ib, vb))) => format!(
            "{} ({} vs {})",
            difference_verdict((ma, va), (mb, vb), 1.0, 2).text,
            progress_cell(Some((ma, ia))),
            progress_cell(Some((mb, ib)))
        ),
        _ => "no evaluation".into(),
    }
}

fn opt(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map(|x| format!("{:.*}", digits, x * scale))
        .unwrap_or_else(|| "-".into())
}

/// Reads one metric of a report.
type MetricOf = fn(&valuerl_metrics::MetricsReport) -> Option<f64>;

/// A metric with its bootstrap interval.
fn with_ci(v: Option<f64>, ci: Option<(f64, f64)>, scale: f64, digits: usize) -> String {
    match ci {
        Some((lo, hi)) => format!(
            "{} [{:.*}, {:.*}]",
            opt(v, scale, digits),
            digits,
            lo * scale,
            digits,
            hi * scale
        ),
        None => opt(v, scale, digits),
    }
}

/// Whether `a` beats `b`, each given as `(estimate, variance of the estimate)`: `holds` when
/// the 95% normal interval of the difference `a - b` lies above zero (the variances add, as
/// for independent evaluations; the subjects share layouts, so with outcomes correlated across
/// them this is conservative), `does not hold (reversed)` when it lies below, else
/// `inconclusive`; followed by the difference and its interval, times `scale` (100: points).
fn difference_verdict(a: (f64, f64), b: (f64, f64), scale: f64, digits: usize) -> Judged {
    let d = a.0 - b.0;
    let half = 1.96 * (a.1 + b.1).sqrt();
    let (verdict, words) = if d - half > 0.0 {
        (Verdict::Holds, "holds")
    } else if d + half < 0.0 {
        (Verdict::DoesNotHold, "does not hold (reversed)")
    } else {
        (
            Verdict::Inconclusive,
            "inconclusive (the difference's interval spans zero)",
        )
    };
    Judged::new(
        verdict,
        format!(
            "{words}, difference {:+.*} [{:+.*}, {:+.*}]",
            digits,
            scale * d,
            digits,
            scale * (d - half),
            digits,
            scale * (d + half)
        ),
    )
}

/// [`difference_verdict`] on two subjects' success rates, in points, with the smallest
/// difference from `b` the comparison could detect ([`detectable`]).
fn verdict(a: &Pooled, b: &Pooled) -> Judged {
    let j = difference_verdict((a.rate, a.var), (b.rate, b.var), 100.0, 0);
    Judged::new(
        j.verdict,
        format!(
            "{}; detectable: {:.0} points",
            j.text,
            100.0 * detectable(a, b)
        ),
    )
}

/// The number of independent episodes a pooled rate is worth: its binomial variance over its
/// pooled variance (fewer than its episodes when the seeds disagree), or its episodes when the
/// rate is 0 or 1 (no spread to measure).
fn effective_episodes(p: &Pooled) -> f64 {
    let binomial = p.rate * (1.0 - p.rate);
    let episodes = p.episodes.max(1) as f64;
    if p.var > 0.0 && binomial > 0.0 {
        (binomial / p.var).clamp(1.0, episodes)
    } else {
        episodes
    }
}

/// The smallest improvement `d` over `base`'s rate that a comparison of `a` with `base`
/// detects (the difference's 95% interval clear of zero) with 80% power:
/// `d = (z_0.975 + z_0.8) sqrt(p (1 - p) / n_base + (p + d) (1 - p - d) / n_a)` with `p` the
/// base rate and `n` each side's [`effective_episodes`], solved by fixed-point iteration. It
/// comes from the base rate, the evaluation episodes and, through the pooled variance, the
/// seeds.
fn detectable(a: &Pooled, base: &Pooled) -> f64 {
    let k = 1.959_964 + 0.841_621;
    let (na, nb) = (effective_episodes(a), effective_episodes(base));
    let p = base.rate.clamp(0.0, 1.0);
    let mut d: f64 = 0.5;
    for _ in 0..200 {
        let q = (p + d).min(1.0);
        let next = k * (p * (1.0 - p) / nb + q * (1.0 - q) / na).sqrt();
        if (next - d).abs() < 1e-9 {
            break;
        }
        d = next;
    }
    d
}

/// The finding "`a_name` beats `b_name`" (`claim`) from their pooled success (primary) and
/// subgoals completed (secondary), or `not tested` naming what is missing.
fn pairwise_finding(
    task: &str,
    claim: &str,
    (a_name, a): (&str, Option<&Pooled>),
    (b_name, b): (&str, Option<&Pooled>),
) -> Finding {
    let judged = match (a, b) {
        (Some(a), Some(b)) => {
            let j = verdict(a, b);
            Judged::new(
                j.verdict,
                format!(
                    "{} ({a_name} {} vs {b_name} {}); by subgoals completed (secondary): {}",
                    j.text,
                    pct(a),
                    pct(b),
                    progress_verdict(a.subgoals, b.subgoals)
                ),
            )
        }
        _ => Judged::new(
            Verdict::NotTested,
            format!("not tested (needs {a_name} and {b_name})"),
        ),
    };
    Finding::new(task, claim, judged)
}

/// Figure 6 / Table 2 analogue: success per round of each online variant (pooled over its
/// online replicates), the gate trace and the finding "online value-guided improvement beats
/// DAgger".
fn online_section(
    md: &mut String,
    findings: &mut Vec<Finding>,
    dir: &Path,
    root: &Path,
    kind: valuerl_sim::Task,
    res: &StudyResults,
) -> Result<()> {
    let task = kind.name();
    let _ = writeln!(md, "### Figure 6 / Table 2 analogue: online improvement\n");
    let cfg = &res.config;
    let runs: Vec<&valuerl_online::OnlineSummary> = res
        .online
        .iter()
        .filter(|(t, _)| t == task)
        .map(|(_, s)| s)
        .collect();
    if runs.is_empty() {
        let _ = writeln!(md, "Not run (`online_variants` is empty).\n");
        paper_online(md, kind);
        findings.push(Finding::new(
            task,
            "online value-guided improvement beats DAgger",
            Judged::new(
                Verdict::NotTested,
                "not tested (no online variants configured)",
            ),
        ));
        return Ok(());
    }
    let rounds = runs.iter().map(|s| s.rounds.len()).max().unwrap_or(0);
    let from = if cfg.policy_seeds >= cfg.online_seeds {
        "run k from VG-Strict's training replicate k".to_string()
    } else if cfg.policy_seeds == 1 {
        "every run from the one VG-Strict policy".to_string()
    } else {
        format!(
            "run k from VG-Strict's training replicate k modulo {}",
            cfg.policy_seeds
        )
    };
    let replicates = if cfg.online_seeds > 1 {
        format!(
            "{} online runs per variant (seeds {}), {from}; each round's success is pooled \
             over them with the offline policies' two-level bootstrap interval",
            cfg.online_seeds,
            seed_list(&cfg.replicate_seeds(cfg.online_seeds))
        )
    } else {
        format!(
            "One online run per variant (seed {}), from VG-Strict's training seed {}; intervals \
             are 95% Wilson intervals over evaluation episodes",
            cfg.seed, cfg.seed
        )
    };
    let _ = writeln!(
        md,
        "Every variant starts from the VG-Strict policy of the largest data size (round 0) and evaluates on the offline evaluation's layouts (seed {}). Each round: {} rollouts with a scripted {} operator intervening (its hesitation pauses alone are {:.0}% of its steps; careless attempts come on top). {replicates}.\n",
        runs[0].eval_seed,
        runs[0]
            .rounds
            .get(1)
            .and_then(|r| r.collected.as_ref())
            .map_or(0, |c| c.rollouts),
        cfg.online_human.name(),
        100.0 * valuerl_sim::profile::ProfileParams::of(cfg.online_human).hesitation_share()
    );
    let pooled = |v: &str, round: usize| pooled_round(res, task, v, round);
    online_table(md, dir, task, &runs, rounds, &pooled)?;
    corrections_table(md, &runs, rounds);
    gate_trace(md, dir, root, task, cfg.seed)?;
    paper_online(md, kind);
    online_power(md, pooled("online-strict", 0).as_ref());
    let last = rounds.saturating_sub(1);
    let at = |v: &str, round: usize| pooled(v, round).filter(|_| rounds > 1);
    let (strict, nh, dagger) = (
        at("online-strict", last),
        at("online-nh", last),
        at("dagger", last),
    );
    findings.push(pairwise_finding(
        task,
        &format!("online value-guided improvement (Online-Strict) beats DAgger after round {last}"),
        ("online-strict", strict.as_ref()),
        ("dagger", dagger.as_ref()),
    ));
    findings.push(pairwise_finding(
        task,
        &format!(
            "more reliable values give better online improvement (Online-Strict beats Online-NH after round {last})"
        ),
        ("online-strict", strict.as_ref()),
        ("online-nh", nh.as_ref()),
    ));
    findings.push(pairwise_finding(
        task,
        &format!("DAgger falls over the rounds (its round 0 beats its round {last})"),
        ("dagger round 0", at("dagger", 0).as_ref()),
        (&format!("dagger round {last}"), dagger.as_ref()),
    ));
    Ok(())
}

/// What the online comparison can detect: the smallest difference (80% power) between two
/// variants at the base policy's success rate with this run's evaluation episodes and seeds,
/// against the 15 points the paper's one-round differences are about.
fn online_power(md: &mut String, base: Option<&Pooled>) {
    let Some(b) = base else {
        return;
    };
    let d = 100.0 * detectable(b, b);
    let enough = if d <= 15.0 {
        "so a 15-point difference between variants is detectable"
    } else {
        "so this run cannot reliably detect a 15-point difference between variants (that needs more evaluation episodes or online seeds)"
    };
    let _ = writeln!(
        md,
        "Power: at the base policy's {:.0}% success over {} evaluation episodes, two online variants must differ by {d:.0} points to be told apart with 80% power (5% two-sided), {enough}.\n",
        100.0 * b.rate,
        b.episodes
    );
}

/// The paper's online figures for `task` (see [`super::paper`]).
fn paper_online(md: &mut String, kind: valuerl_sim::Task) {
    let _ = writeln!(md, "{}\n", super::paper::online_line(kind));
}

/// Variant `v`'s success in online round `round` of `task`, pooled over its replicates.
fn pooled_round(res: &StudyResults, task: &str, v: &str, round: usize) -> Option<Pooled> {
    let reports: Vec<(Option<u64>, &valuerl_policy::EvalReport)> = res
        .online_evals
        .iter()
        .filter(|e| e.task == task && e.variant == v && e.round == round)
        .map(|e| (Some(e.seed), &e.report))
        .collect();
    // Round 0 is the same base policies for every variant: the same resamples.
    let what = match round {
        0 => format!("report/{task}/online/round-0"),
        _ => format!("report/{task}/online/{v}/round-{round}"),
    };
    Pooled::of(reports, super::plan::seed_for(res.config.seed, &what))
}

/// The online table (success per round, human frames, D_on+ share, a row per variant) and
/// its chart.
fn online_table(
    md: &mut String,
    dir: &Path,
    task: &str,
    runs: &[&valuerl_online::OnlineSummary],
    rounds: usize,
    pooled: &dyn Fn(&str, usize) -> Option<Pooled>,
) -> Result<()> {
    let mut head = "| variant |".to_string();
    let mut sep = "| --- |".to_string();
    for k in 0..rounds {
        let _ = write!(head, " round {k} |");
        sep.push_str(" --- |");
    }
    let _ = writeln!(md, "{head} human frames | D_on+ share |\n{sep} --- | --- |");
    let mut chart = valuerl_plot::LineChart::new(
        format!("{task}: success per online round"),
        "round",
        "success rate",
    );
    chart.y_range = Some((0.0, 1.0));
    chart.integer_x = true;
    chart.legend = valuerl_plot::LegendPosition::Outside;
    chart.x_range = Some((-0.3, rounds.max(2) as f64 - 0.7));
    let variants = online_variants(runs);
    for (i, v) in variants.iter().enumerate() {
        let mut row = format!("| {v} |");
        let mut pts = Vec::new();
        let mut bars = Vec::new();
        let x_of =
            |round: usize| round as f64 + dodge(i, variants.len(), rounds.max(2) as f64 - 1.0);
        for round in 0..rounds {
            match pooled(v, round) {
                Some(p) => {
                    let subgoals = p
                        .subgoals_ci()
                        .map(|x| format!("<br>subgoals {}", progress_cell(Some(x))))
                        .unwrap_or_default();
                    let _ = write!(row, " {}{subgoals} |", pct(&p));
                    pts.push((x_of(round), p.rate));
                    bars.push((x_of(round), p.ci.0, p.ci.1));
                }
                None => row.push_str(" - |"),
            }
        }
        let mine: Vec<&valuerl_online::OnlineSummary> = runs
            .iter()
            .copied()
            .filter(|s| s.variant.name() == *v)
            .collect();
        let _ = writeln!(md, "{row} {} |", online_shares(&mine));
        chart
            .series
            .push(valuerl_plot::Series::line(*v, pts).with_errors(bars));
    }
    let png = dir.join(format!("{task}_online_success.png"));
    valuerl_plot::line_chart_png(&png, &chart)?;
    let _ = writeln!(md, "\n![online success]({task}_online_success.png)\n");
    Ok(())
}

/// The online variants of `runs`, each once, in the order of their first run.
fn online_variants(runs: &[&valuerl_online::OnlineSummary]) -> Vec<&'static str> {
    let mut variants: Vec<&'static str> = Vec::new();
    for s in runs {
        if !variants.contains(&s.variant.name()) {
            variants.push(s.variant.name());
        }
    }
    variants
}

/// The x offset of series `i` of `n` in a figure whose x axis spans `span`, so that their
/// error bars at the same x sit side by side (1.5% of the span apart).
fn dodge(i: usize, n: usize, span: f64) -> f64 {
    (i as f64 - (n.max(1) - 1) as f64 / 2.0) * 0.015 * span
}

/// The human's corrections per round of each variant, over its online runs: the share of the
/// rollouts' frames the human chose and the share of those that were flawed (hesitation, a
/// careless attempt).
fn corrections_table(md: &mut String, runs: &[&valuerl_online::OnlineSummary], rounds: usize) {
    let mut head = "| variant |".to_string();
    let mut sep = "| --- |".to_string();
    for k in 1..rounds {
        let _ = write!(head, " round {k} |");
        sep.push_str(" --- |");
    }
    let _ = writeln!(
        md,
        "Human corrections per round (collected before the round's training): the share of rollout frames the human chose, and how many of those were flawed (hesitation or a careless attempt).\n\n{head}\n{sep}"
    );
    let variants = online_variants(runs);
    for v in variants {
        let mut row = format!("| {v} |");
        for k in 1..rounds {
            let (human, frames, flawed) = runs
                .iter()
                .filter(|s| s.variant.name() == v)
                .filter_map(|s| s.rounds.get(k).and_then(|r| r.collected.as_ref()))
                .fold((0, 0, 0), |(h, f, b), c| {
                    (
                        h + c.intervention_frames,
                        f + c.frames,
                        b + c.suboptimal_intervention_frames,
                    )
                });
            if frames == 0 {
                row.push_str(" - |");
            } else {
                let _ = write!(
                    row,
                    " {:.0}% human, {:.0}% of it flawed |",
                    100.0 * human as f64 / frames as f64,
                    100.0 * flawed as f64 / human.max(1) as f64
                );
            }
        }
        let _ = writeln!(md, "{row}");
    }
    let _ = writeln!(md);
}

/// The share of human frames over a variant's rounds and of D_on+ (High) in its last
/// round, as the online table's last two cells.
fn online_shares(runs: &[&valuerl_online::OnlineSummary]) -> String {
    let (human, frames) = runs
        .iter()
        .flat_map(|s| s.rounds.iter())
        .filter_map(|r| r.collected.as_ref())
        .fold((0, 0), |(h, f), c| {
            (h + c.intervention_frames, f + c.frames)
        });
    let highs: Vec<f64> = runs
        .iter()
        .filter_map(|s| s.rounds.last().and_then(|r| r.online_high_fraction))
        .collect();
    let high = if highs.is_empty() {
        "-".to_string()
    } else {
        format!(
            "{:.0}%",
            100.0 * highs.iter().sum::<f64>() / highs.len() as f64
        )
    };
    format!(
        "{:.0}% | {high}",
        100.0 * human as f64 / frames.max(1) as f64
    )
}

/// Online-Strict's gate trace (Figure 7 analogue), copied into the report when it was made.
fn gate_trace(md: &mut String, dir: &Path, root: &Path, task: &str, seed: u64) -> Result<()> {
    let gate = root.join(format!("online/{task}/online-strict/gate.png"));
    if gate.exists() {
        let dst = dir.join(format!("{task}_gate.png"));
        std::fs::copy(&gate, &dst).with_context(|| format!("{}", gate.display()))?;
        let _ = writeln!(
            md,
            "Gate trace of Online-Strict's last adapter (seed {seed}) over evaluation episode 0 (Figure 7 analogue):\n\n![gate]({task}_gate.png)\n"
        );
    }
    Ok(())
}

/// Table 1's downstream policy of the estimator named `h`: the quality-conditioned policy
/// trained on its strict labels (none for the image-only reference).
fn downstream(h: &str) -> Option<valuerl_policy::Variant> {
    History::ALL
        .into_iter()
        .find(|x| x.name() == h)
        .and_then(strict_policy_of)
}

/// Write the report files under `root/report`; returns the summary to print (where the
/// report is and its findings' verdicts).
pub fn write(root: &Path, res: &StudyResults) -> Result<String> {
    let dir = root.join("report");
    std::fs::create_dir_all(&dir).with_context(|| format!("{}", dir.display()))?;
    let cfg = &res.config;
    // The config's names as the report prints them.
    let tasks: Vec<String> = cfg.task_names().iter().map(|t| t.to_string()).collect();
    let variants: Vec<String> = cfg.variants.iter().map(|v| v.name().to_string()).collect();
    let histories: Vec<String> = cfg.histories.iter().map(|h| h.name().to_string()).collect();
    let estimators: Vec<String> = cfg
        .value_estimators()
        .iter()
        .map(|e| e.name().to_string())
        .collect();
    let mut md = String::new();
    preamble(&mut md, res, &tasks);
    let largest = cfg.episodes.iter().copied().max().unwrap_or(0);
    let pooled = pool_evals(res);
    let mut findings = Vec::new();
    for (task, &kind) in tasks.iter().zip(&cfg.tasks) {
        let _ = writeln!(md, "## {task}\n");
        let sec = Section {
            res,
            cfg,
            task,
            kind,
            largest,
            pooled: &pooled,
            variants: &variants,
            histories: &histories,
            estimators: &estimators,
            dir: &dir,
            root,
        };
        table1_section(&mut md, &mut findings, &sec);
        correlation_section(&mut md, &mut findings, &sec);
        offline_section(&mut md, &sec)?;
        offline_findings(&mut findings, &sec);
        progress_section(&mut md, &sec);
        failure_section(&mut md, &sec);
        labels_section(&mut md, &sec);
        value_curves_section(&mut md, &sec)?;
        online_section(&mut md, &mut findings, &dir, root, kind, res)?;
    }
    let _ = writeln!(md, "## Findings\n");
    for f in &findings {
        let _ = writeln!(md, "- {f}");
    }
    let _ = writeln!(
        md,
        "\n## Time per stage\n\n| stage | seconds |\n| --- | --- |"
    );
    for (s, t) in &res.timings {
        let _ = writeln!(md, "| {s} | {t:.1} |");
    }
    valuerl_fs::write(&dir.join("report.md"), md.as_bytes())?;
    let mut json = serde_json::to_value(res)?;
    json["findings"] = serde_json::json!(findings);
    json["paper_numbers"] = serde_json::to_value(super::paper::numbers())?;
    valuerl_fs::write(&dir.join("report.json"), &serde_json::to_vec_pretty(&json)?)?;
    Ok(summary(&dir, &findings))
}

/// The report's title and what the run was: settings, how intervals are made, the machine.
fn preamble(md: &mut String, res: &StudyResults, tasks: &[String]) {
    let cfg = &res.config;
    let _ = writeln!(md, "# valuerl study report\n");
    let seeds = seed_list(&cfg.replicate_seeds(cfg.policy_seeds));
    let intervals = if cfg.policy_seeds > 1 {
        format!(
            "Each policy is trained with {} seeds ({seeds}), every one evaluated on the same layouts; \
             a policy's success is pooled over them, with a 95% two-level percentile-bootstrap \
             interval (seeds drawn with replacement, then each drawn seed's episodes; {} resamples, \
             seeded), which with this few seeds still understates the seed-to-seed spread: the \
             per-seed rates follow each cell. The references' intervals are 95% Wilson intervals \
             over evaluation episodes",
            cfg.policy_seeds,
            super::pool::RESAMPLES
        )
    } else {
        format!(
            "Each policy is trained once (seed {seeds}); success intervals are 95% Wilson intervals \
             over evaluation episodes and do not cover the training seed's variation"
        )
    };
    let members = valuerl_policy::PolicyConfig::preset(&cfg.policy_preset)
        .map(|c| c.model.members)
        .unwrap_or(1);
    let intervals = if members > 1 {
        format!(
            "{intervals}. Each policy (preset `{}`) is an ensemble of {members} networks trained \
             from seeds derived from its own, one drawn per action chunk",
            cfg.policy_preset
        )
    } else {
        intervals
    };
    let steps = match cfg.guided_policy_steps {
        Some(g) if g != cfg.policy_steps => format!(
            "{} steps for BC, {g} for the quality-conditioned variants",
            cfg.policy_steps
        ),
        _ => format!("{} steps", cfg.policy_steps),
    };
    let _ = writeln!(
        md,
        "Seed {} (every stage derives its draws from it); tasks {:?}; dataset sizes {:?} episodes \
         (mix {}); value preset `{}` ({} steps, T_max {} frames, C_fail {}); policy preset `{}` \
         ({steps}); {} evaluation episodes per policy, on the same layouts for every subject. \
         {intervals}. Reliability metrics come with 95% percentile-bootstrap intervals over the \
         scored episodes (200 resamples, seeded).\n",
        cfg.seed,
        tasks,
        cfg.episodes,
        cfg.mix,
        cfg.value_preset,
        cfg.value_steps,
        cfg.t_max,
        cfg.c_fail,
        cfg.policy_preset,
        cfg.eval_episodes
    );
    if let Some(m) = &res.machine {
        let _ = writeln!(
            md,
            "Computed on {m}. The same config and seed give byte-identical outputs on a machine \
             whose `gemm` kernels and cache sizes are these. Elsewhere the matmul microkernels \
             round differently, and the policy recipe is sensitive enough to rounding that one \
             run's success can move by more than its interval (docs/policy.md): compare \
             variants over seeds.\n"
        );
    }
}

/// Where the report is, and how many findings hold, do not hold, are inconclusive or were
/// not tested.
fn summary(dir: &Path, findings: &[Finding]) -> String {
    let counts = Verdict::ALL.map(|v| findings.iter().filter(|f| f.verdict == v).count());
    format!(
        "report: {}\nfindings: {} hold, {} do not hold, {} inconclusive, {} not tested (listed in the report's Findings section)",
        dir.join("report.md").display(),
        counts[0],
        counts[1],
        counts[2],
        counts[3]
    )
}

/// What every section of one task's report reads.
struct Section<'a> {
    res: &'a StudyResults,
    cfg: &'a super::config::StudyConfig,
    task: &'a String,
    /// The task `task` names.
    kind: valuerl_sim::Task,
    largest: usize,
    pooled: &'a BTreeMap<SubjectKey, Pooled>,
    variants: &'a [String],
    histories: &'a [String],
    estimators: &'a [String],
    /// The report directory.
    dir: &'a Path,
    /// The run directory.
    root: &'a Path,
}

impl Section<'_> {
    /// The pooled evaluation of subject `v` of `task` at `n` episodes.
    fn find(&self, task: &str, n: usize, v: &str) -> Option<&Pooled> {
        self.pooled.get(&(task.to_string(), n, v.to_string()))
    }
}

/// Table 1 analogue: each estimator's reliability metrics with intervals, its downstream policy's
/// success, and the verdict on "short history gives the most reliable values".
fn table1_section(md: &mut String, findings: &mut Vec<Finding>, s: &Section<'_>) {
    let (res, cfg, task, largest) = (s.res, s.cfg, s.task, s.largest);
    let find = |task: &str, n: usize, v: &str| s.find(task, n, v);
    let _ = writeln!(
        md,
        "### Table 1 analogue: value reliability and downstream success\n"
    );
    let scored_on = res
        .scored_on
        .iter()
        .find(|x| &x.0 == task)
        .map_or("the largest training dataset", |x| x.1.as_str());
    let _ = writeln!(
        md,
        "Scored on {scored_on}, from each estimator's raw per-frame prediction (`value_raw`; the error \
         metrics smooth it once, Savitzky-Golay with the 30 Hz window converted to the data's fps). \
         Stage VOC is the mean within-stage Spearman correlation of the value with time on successful \
         episodes (not in the paper). `{}` is the study's value preset; `{IMAGE_ONLY}` is the image-only \
         preset `{}` with the short history, the paper's kind of estimator, scored beside it.\n",
        cfg.value_preset,
        cfg.value_image_only_preset.as_deref().unwrap_or("-"),
    );
    let _ = writeln!(
        md,
        "| history | MOR % | Bump Ratio | Bump Mag (frames) | Sensitivity (frames) | Slope (frames/frame) | VOC | stage VOC | downstream policy | success (n = {largest}) |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    let ci_of = |h: &str| {
        res.metric_ci
            .iter()
            .find(|x| &x.0 == task && x.1 == h)
            .map(|x| x.2.clone())
            .unwrap_or_default()
    };
    for (_, h, m) in res.metrics.iter().filter(|x| &x.0 == task) {
        let ci = ci_of(h);
        let (pol, rep) = match downstream(h) {
            Some(v) => (v.paper_name(), find(task, largest, v.name())),
            None => ("-", None),
        };
        let _ = writeln!(
            md,
            "| {h} | {} | {} | {} | {} | {} | {} | {} | {pol} | {} |",
            with_ci(m.mor, ci.mor, 100.0, 1),
            with_ci(m.bump_ratio, ci.bump_ratio, 1.0, 3),
            with_ci(m.bump_magnitude_frames, ci.bump_magnitude_frames, 1.0, 2),
            with_ci(
                m.error_sensitivity_frames,
                ci.error_sensitivity_frames,
                1.0,
                1
            ),
            with_ci(m.error_slope_frames, ci.error_slope_frames, 1.0, 2),
            with_ci(m.voc_spearman, ci.voc_spearman, 1.0, 3),
            with_ci(m.stage_voc, ci.stage_voc, 1.0, 3),
            if h == IMAGE_ONLY {
                "-".to_string()
            } else {
                rep.map(pct).unwrap_or_else(|| "not trained".into())
            }
        );
    }
    let _ = writeln!(md, "\n{}\n", super::paper::table1_line(s.kind));
    let ablation: Vec<(String, MetricCi, valuerl_metrics::MetricsReport)> = res
        .metrics
        .iter()
        .filter(|x| &x.0 == task && x.1 != IMAGE_ONLY)
        .map(|x| (x.1.clone(), ci_of(&x.1), x.2.clone()))
        .collect();
    let (t1_verdict, lines) = table1_verdict(&ablation);
    for l in &lines {
        let _ = writeln!(md, "- {l}");
    }
    let _ = writeln!(
        md,
        "\n*Short history gives the most reliable values* (best, with its interval clear of every other \
         history's, on a majority of the paper's five metrics): **{}**.\n",
        t1_verdict.text
    );
    findings.push(Finding::new(
        task,
        "short history gives the most reliable values (Table 1's five metrics, held out)",
        t1_verdict,
    ));
}

/// Spearman rank correlation of each reliability metric with downstream success (and
/// subgoals completed) across the history variants.
fn correlation_section(md: &mut String, findings: &mut Vec<Finding>, s: &Section<'_>) {
    let (res, cfg, task, largest) = (s.res, s.cfg, s.task, s.largest);
    let find = |task: &str, n: usize, v: &str| s.find(task, n, v);
    let seeds = seed_list(&cfg.replicate_seeds(cfg.policy_seeds));
    // Rank correlation of each metric with downstream success across history variants.
    let mut pairs: Vec<(&valuerl_metrics::MetricsReport, f64, Option<f64>)> = Vec::new();
    for (_, h, m) in res.metrics.iter().filter(|x| &x.0 == task) {
        let Some(v) = downstream(h) else {
            continue;
        };
        if let Some(r) = find(task, largest, v.name()) {
            pairs.push((m, r.rate, r.subgoals_ci().map(|p| p.0)));
        }
    }
    let _ = writeln!(
        md,
        "Spearman rank correlation of each reliability metric with downstream success (and, secondary, subgoals \
         completed) across the {} history variants with a downstream policy ({} training seed{} each: {seeds}; \
         {} evaluation episodes per seed):\n",
        pairs.len(),
        cfg.policy_seeds,
        if cfg.policy_seeds == 1 { "" } else { "s" },
        cfg.eval_episodes
    );
    let success: Vec<f64> = pairs.iter().map(|p| p.1).collect();
    let subgoals: Option<Vec<f64>> = pairs.iter().map(|p| p.2).collect();
    let metric_cols: [(&str, MetricOf); 6] = [
        ("MOR", |m| m.mor),
        ("Bump Ratio", |m| m.bump_ratio),
        ("Bump Magnitude", |m| m.bump_magnitude_frames),
        ("Error Sensitivity", |m| m.error_sensitivity_frames),
        ("Error Slope", |m| m.error_slope_frames),
        ("VOC", |m| m.voc_spearman),
    ];
    // One line per downstream measure: success, then subgoals completed (secondary).
    let downstream: [(&str, Option<&Vec<f64>>); 2] =
        [("success", Some(&success)), ("subgoals", subgoals.as_ref())];
    for (what, ys) in downstream {
        let mut cells = Vec::new();
        for (name, get) in metric_cols {
            let xs: Option<Vec<f64>> = pairs.iter().map(|p| get(p.0)).collect();
            let cell = match (xs, ys) {
                _ if pairs.len() < 3 => "needs 3 variants".to_string(),
                (_, None) => format!("no {what} figures"),
                (_, Some(ys)) if ys.windows(2).all(|w| w[0] == w[1]) => {
                    format!("undefined (equal {what})")
                }
                (Some(xs), Some(ys)) => valuerl_metrics::spearman(&xs, ys)
                    .map(|r| format!("{r:+.2}"))
                    .unwrap_or_else(|| "undefined".into()),
                (None, _) => "metric missing".into(),
            };
            cells.push(format!("{name}: {cell}"));
        }
        let _ = writeln!(md, "With downstream {what}: {}\n", cells.join("; "));
    }
    findings.push(Finding::new(
        task,
        "more reliable values predict downstream success (rank correlation of Table 1's five metrics with success across history variants)",
        correlation_verdict(&pairs),
    ));
}

/// Fewest variants a rank correlation gets an interval from.
const MIN_CORRELATION_VARIANTS: usize = 5;

/// The verdict on "reliability metrics predict downstream success" from `(metrics, success,
/// _)` per variant: `too few variants` below [`MIN_CORRELATION_VARIANTS`]; else each paper
/// metric's Spearman correlation with its 95% Fisher-z interval (standard error
/// `sqrt(1.06 / (n - 3))`, Fieller, Hartley and Pearson 1957), and `holds` when a majority of
/// the five have an interval clear of zero in the direction the paper marks as better
/// (positive for MOR, Sensitivity and Slope, negative for the bumps), `does not hold` when a
/// majority are clear the other way, else `inconclusive`.
fn correlation_verdict(pairs: &[(&valuerl_metrics::MetricsReport, f64, Option<f64>)]) -> Judged {
    let n = pairs.len();
    if n < MIN_CORRELATION_VARIANTS {
        return Judged::new(
            Verdict::NotTested,
            format!(
                "too few variants ({n} with a downstream policy; an interval needs at least {MIN_CORRELATION_VARIANTS})"
            ),
        );
    }
    let success: Vec<f64> = pairs.iter().map(|p| p.1).collect();
    let half = 1.959_964 * (1.06 / (n as f64 - 3.0)).sqrt();
    let (mut agree, mut against, mut cells) = (0, 0, Vec::new());
    for (name, value, _, higher) in TABLE1_METRICS {
        let xs: Option<Vec<f64>> = pairs.iter().map(|p| value(p.0)).collect();
        let Some(r) = xs.and_then(|xs| valuerl_metrics::spearman(&xs, &success)) else {
            cells.push(format!("{name} undefined"));
            continue;
        };
        let z = r.clamp(-0.999_999, 0.999_999).atanh();
        let (lo, hi) = ((z - half).tanh(), (z + half).tanh());
        let sign = if higher { 1.0 } else { -1.0 };
        if sign * lo > 0.0 && sign * hi > 0.0 {
            agree += 1;
        } else if sign * lo < 0.0 && sign * hi < 0.0 {
            against += 1;
        }
        cells.push(format!("{name} {r:+.2} [{lo:+.2}, {hi:+.2}]"));
    }
    let (verdict, words) = if agree >= 3 {
        (Verdict::Holds, "holds")
    } else if against >= 3 {
        (Verdict::DoesNotHold, "does not hold")
    } else {
        (Verdict::Inconclusive, "inconclusive")
    };
    Judged::new(
        verdict,
        format!("{words} ({n} variants: {})", cells.join("; ")),
    )
}

/// Figure 5 analogue: offline success against data size, as a table and a plot.
fn offline_section(md: &mut String, s: &Section<'_>) -> Result<()> {
    let (cfg, task) = (s.cfg, s.task);
    let find = |task: &str, n: usize, v: &str| s.find(task, n, v);
    let variants = s.variants;
    let dir = s.dir;
    let _ = writeln!(
        md,
        "### Figure 5 analogue: offline success against data size\n"
    );
    let _ = writeln!(md, "{}", size_header(&cfg.episodes));
    let mut chart = valuerl_plot::LineChart::new(
        format!("{task}: success against data size"),
        "demonstration episodes",
        "success rate",
    );
    chart.y_range = Some((0.0, 1.0));
    chart.legend = valuerl_plot::LegendPosition::Outside;
    chart.integer_x = true;
    let (lo, hi) = (
        cfg.episodes.iter().copied().min().unwrap_or(0) as f64,
        cfg.episodes.iter().copied().max().unwrap_or(0) as f64,
    );
    let pad = 0.08 * (hi - lo).max(1.0);
    chart.x_range = Some((lo - pad, hi + pad));
    for (i, v) in variants.iter().enumerate() {
        let mut row = format!("| {v} |");
        let mut pts = Vec::new();
        let mut bars = Vec::new();
        let x_of = |n: usize| n as f64 + dodge(i, variants.len(), (hi - lo).max(1.0));
        for &n in &cfg.episodes {
            match find(task, n, v) {
                Some(r) => {
                    let _ = write!(row, " {} |", pct(r));
                    pts.push((x_of(n), r.rate));
                    bars.push((x_of(n), r.ci.0, r.ci.1));
                }
                None => row.push_str(" - |"),
            }
        }
        let _ = writeln!(md, "{row}");
        chart
            .series
            .push(valuerl_plot::Series::line(v.clone(), pts).with_errors(bars));
    }
    for name in ["random", "scripted-expert"] {
        if let Some(r) = find(task, 0, name) {
            let _ = writeln!(md, "| {name} (reference) | {} |", pct(r));
        }
    }
    let png = dir.join(format!("{task}_offline_success.png"));
    valuerl_plot::line_chart_png(&png, &chart)?;
    let _ = writeln!(md, "\n![offline success]({task}_offline_success.png)\n");
    let _ = writeln!(md, "{}\n", super::paper::scaling_line(s.kind));
    Ok(())
}

/// The offline findings: value guidance (VG-Strict) beats BC at every data size and its gap
/// grows with data; more reliable values give better policies (VG-Strict beats VG-NH and
/// VG-LH); the best threshold is task-dependent (strict on chip insertion, soft on block
/// disassembly, paper section 4.2).
fn offline_findings(findings: &mut Vec<Finding>, s: &Section<'_>) {
    let (cfg, task, largest) = (s.cfg, s.task, s.largest);
    let find = |task: &str, n: usize, v: &str| s.find(task, n, v);
    let mut sizes = cfg.episodes.clone();
    sizes.sort_unstable();
    for &n in &sizes {
        findings.push(pairwise_finding(
            task,
            &format!("value-guided pretraining (VG-Strict) beats BC at {n} episodes"),
            ("vg-strict", find(task, n, "vg-strict")),
            ("bc", find(task, n, "bc")),
        ));
    }
    for (other, paper, history) in [
        ("vg-nh", "VG-NH", "no-history"),
        ("vg-lh", "VG-LH", "long-history"),
    ] {
        findings.push(pairwise_finding(
            task,
            &format!(
                "more reliable values give better policies (VG-Strict, short-history labels, beats {paper}, {history} labels, at {largest} episodes)"
            ),
            ("vg-strict", find(task, largest, "vg-strict")),
            (other, find(task, largest, other)),
        ));
    }
    // The paper's section 4.2: strict on chip insertion, soft on block disassembly.
    let (better, worse, claim) = match s.kind {
        valuerl_sim::Task::BlockDisassembly => ("vg-soft", "vg-strict", "VG-Soft beats VG-Strict"),
        valuerl_sim::Task::ChipInsertion => ("vg-strict", "vg-soft", "VG-Strict beats VG-Soft"),
    };
    findings.push(pairwise_finding(
        task,
        &format!("the best quality threshold is task-dependent ({claim} at {largest} episodes)"),
        (better, find(task, largest, better)),
        (worse, find(task, largest, worse)),
    ));
    let smallest = cfg.episodes.iter().copied().min().unwrap_or(0);
    if let (Some(a0), Some(b0), Some(a1), Some(b1)) = (
        find(task, smallest, "vg-strict"),
        find(task, smallest, "bc"),
        find(task, largest, "vg-strict"),
        find(task, largest, "bc"),
    ) {
        // Each gap's variance under the normal approximation (independent evaluations):
        // a success rate's and a mean's from their pooling (binomial or bootstrap).
        let var_mean = |r: &Pooled| r.subgoals.map_or(0.0, |s| s.2);
        let mean = |r: &Pooled| r.subgoals.map_or(0.0, |s| s.0);
        let rate_gap = [
            (a0.rate - b0.rate, a0.var + b0.var),
            (a1.rate - b1.rate, a1.var + b1.var),
        ];
        let mean_gap = [
            (mean(a0) - mean(b0), var_mean(a0) + var_mean(b0)),
            (mean(a1) - mean(b1), var_mean(a1) + var_mean(b1)),
        ];
        let (rg, (rlo, rhi)) = growth(rate_gap);
        let (mg, (mlo, mhi)) = growth(mean_gap);
        let judged = gap_growth_verdict(rate_gap, largest > smallest);
        let text = format!(
            "{} (gap {:+.0} points at {smallest}, {:+.0} at {largest}; its growth {:+.0} [{:+.0}, {:+.0}]); by subgoals completed (secondary): {} (gap {:+.2} at {smallest}, {:+.2} at {largest}; growth {:+.2} [{:+.2}, {:+.2}])",
            judged.text,
            100.0 * rate_gap[0].0,
            100.0 * rate_gap[1].0,
            100.0 * rg,
            100.0 * rlo,
            100.0 * rhi,
            gap_growth_verdict(mean_gap, largest > smallest).text,
            mean_gap[0].0,
            mean_gap[1].0,
            mg,
            mlo,
            mhi,
        );
        findings.push(Finding::new(
            task,
            "the VG-Strict - BC gap grows with data",
            Judged::new(judged.verdict, text),
        ));
    }
}

/// Subgoals completed per policy and data size.
fn progress_section(md: &mut String, s: &Section<'_>) {
    let (cfg, task) = (s.cfg, s.task);
    let find = |task: &str, n: usize, v: &str| s.find(task, n, v);
    let variants = s.variants;
    // Progress: subgoals completed, which still ranks policies when few succeed.
    let _ = writeln!(
        md,
        "### Subgoals completed (mean over evaluation episodes, 95% interval)\n\nThe index of the furthest stage each episode reached (0: the first subgoal was never completed; a success ends at the last stage); a secondary measure that still separates policies when success rates are all near zero.\n"
    );
    let _ = writeln!(md, "{}", size_header(&cfg.episodes));
    for v in variants
        .iter()
        .map(String::as_str)
        .chain(["random", "scripted-expert"])
    {
        let mut row = format!("| {v} |");
        let sizes: Vec<usize> = if v == "random" || v == "scripted-expert" {
            vec![0]
        } else {
            cfg.episodes.clone()
        };
        for n in sizes {
            match find(task, n, v) {
                Some(r) => {
                    let _ = write!(row, " {} |", progress(r));
                }
                None => row.push_str(" - |"),
            }
        }
        let _ = writeln!(md, "{row}");
    }
    let _ = writeln!(md);
}

/// Failures per group and final stage of every subject at the largest size.
fn failure_section(md: &mut String, s: &Section<'_>) {
    let (res, cfg, task, largest) = (s.res, s.cfg, s.task, s.largest);
    let _ = writeln!(md, "### Failure breakdown by stage (n = {largest})\n");
    let _ = writeln!(
        md,
        "| subject | failures by group | by final stage |\n| --- | --- | --- |"
    );
    for e in &res.evals {
        if e.task == *task && (e.episodes == largest || e.episodes == 0) {
            let who = match e.policy_seed {
                Some(s) if cfg.policy_seeds > 1 => format!("{} (seed {s})", e.subject),
                _ => e.subject.clone(),
            };
            let _ = writeln!(
                md,
                "| {who} | {:?} | {:?} |",
                e.report.failure_groups, e.report.failures_by_stage
            );
        }
    }
}

/// Strict label histograms of the largest dataset, per operator, per stage, and their
/// separation.
fn labels_section(md: &mut String, s: &Section<'_>) {
    let (res, task) = (s.res, s.task);
    let (histories, estimators) = (s.histories, s.estimators);
    let _ = writeln!(
        md,
        "\n### Strict label histograms (largest dataset), Low / Medium / High frames\n"
    );
    let _ = writeln!(
        md,
        "| history | operator | Low | Medium | High |\n| --- | --- | --- | --- | --- |"
    );
    for (t, h, p, c) in &res.labels {
        if t == task {
            let _ = writeln!(md, "| {h} | {p} | {} | {} | {} |", c[0], c[1], c[2]);
        }
    }
    label_stage_section(md, task, histories, res);
    label_separation_section(md, task, estimators, res);
}

/// Each history's value curve of a successful episode.
fn value_curves_section(md: &mut String, s: &Section<'_>) -> Result<()> {
    let task = s.task;
    let (histories, dir, root) = (s.histories, s.dir, s.root);
    let _ = writeln!(
        md,
        "\n### Value curves (a successful episode, subgoals marked, error segments shaded)\n"
    );
    for h in histories {
        let src = root.join(format!("metrics/{task}/{h}/value_curve.png"));
        if src.exists() {
            let name = format!("{task}_{h}_value_curve.png");
            std::fs::copy(&src, dir.join(&name)).with_context(|| format!("{}", src.display()))?;
            let _ = writeln!(md, "{h} history:\n\n![{h} value curve]({name})\n");
        }
    }
    // Online.
    Ok(())
}

/// Seeds as the report lists them (`0`, `0/1/2`).
/// One of Table 1's five metrics: name, accessor of the value and of its interval, and
/// whether higher is better.
type Table1Metric = (
    &'static str,
    fn(&valuerl_metrics::MetricsReport) -> Option<f64>,
    fn(&MetricCi) -> Option<(f64, f64)>,
    bool,
);

/// The paper's five metrics in Table 1's order (MOR, Bump Ratio, Bump Magnitude, Error
/// Sensitivity, Error Slope), with the direction the paper marks as better.
const TABLE1_METRICS: [Table1Metric; 5] = [
    ("MOR", |m| m.mor, |c| c.mor, true),
    ("Bump Ratio", |m| m.bump_ratio, |c| c.bump_ratio, false),
    (
        "Bump Magnitude",
        |m| m.bump_magnitude_frames,
        |c| c.bump_magnitude_frames,
        false,
    ),
    (
        "Error Sensitivity",
        |m| m.error_sensitivity_frames,
        |c| c.error_sensitivity_frames,
        true,
    ),
    (
        "Error Slope",
        |m| m.error_slope_frames,
        |c| c.error_slope_frames,
        true,
    ),
];

/// One history's value of a metric and its interval.
type Scored<'a> = (&'a str, f64, Option<(f64, f64)>);

/// Table 1's verdict on "short history is most reliable": per metric, whether `short` has
/// the best point estimate and its 95% interval does not overlap any other history's; the
/// finding holds when that is so on a majority (3 of 5) of the metrics, does not hold when
/// another history is best with a clear interval on a majority, else is inconclusive.
/// Returns the verdict and one line per metric.
pub(crate) fn table1_verdict(
    rows: &[(String, MetricCi, valuerl_metrics::MetricsReport)],
) -> (Judged, Vec<String>) {
    let mut short_wins = 0;
    let mut other_wins = 0;
    let mut lines = Vec::new();
    for (name, value, interval, higher) in TABLE1_METRICS {
        let better = |a: f64, b: f64| if higher { a > b } else { a < b };
        let scored: Vec<Scored<'_>> = rows
            .iter()
            .filter_map(|(h, ci, m)| value(m).map(|v| (h.as_str(), v, interval(ci))))
            .collect();
        let best = scored
            .iter()
            .copied()
            .reduce(|a, b| if better(b.1, a.1) { b } else { a });
        let Some((bh, bv, bci)) = best.filter(|_| scored.len() >= 2) else {
            lines.push(format!("{name}: undefined for some history"));
            continue;
        };
        let clear = bci.is_some_and(|(lo, hi)| {
            scored.iter().filter(|x| x.0 != bh).all(|x| {
                x.2.is_some_and(|(olo, ohi)| if higher { lo > ohi } else { hi < olo })
            })
        });
        match (bh == "short", clear) {
            (true, true) => short_wins += 1,
            (false, true) => other_wins += 1,
            _ => {}
        }
        lines.push(format!(
            "{name} ({}): best {bh} ({bv:.3}){}",
            if higher {
                "higher is better"
            } else {
                "lower is better"
            },
            if clear {
                ", its interval clear of the others'"
            } else {
                ", intervals overlap"
            }
        ));
    }
    let verdict = if short_wins >= 3 {
        Judged::new(Verdict::Holds, "holds")
    } else if other_wins >= 3 {
        Judged::new(
            Verdict::DoesNotHold,
            "does not hold (another history is clearly best on most metrics)",
        )
    } else {
        Judged::new(
            Verdict::Inconclusive,
            "inconclusive (short is not clearly best on a majority of the five metrics)",
        )
    };
    (verdict, lines)
}

fn seed_list(seeds: &[u64]) -> String {
    seeds
        .iter()
        .map(u64::to_string)
        .collect::<Vec<_>>()
        .join("/")
}

/// `(task, demonstration episodes, subject)`.
type SubjectKey = (String, usize, String);

/// Every subject's evaluations pooled over its training seeds, by `(task, episodes, subject)`;
/// each pooling's bootstrap is seeded from the run seed and the subject.
fn pool_evals(res: &StudyResults) -> BTreeMap<SubjectKey, Pooled> {
    let mut groups: BTreeMap<SubjectKey, Vec<(Option<u64>, &valuerl_policy::EvalReport)>> =
        BTreeMap::new();
    for e in &res.evals {
        groups
            .entry((e.task.clone(), e.episodes, e.subject.clone()))
            .or_default()
            .push((e.policy_seed, &e.report));
    }
    groups
        .into_iter()
        .filter_map(|(key, reports)| {
            let what = format!("report/{}/n{}-{}", key.0, key.1, key.2);
            let seed = super::plan::seed_for(res.config.seed, &what);
            Pooled::of(reports, seed).map(|p| (key, p))
        })
        .collect()
}

/// The share of High frames of `c` (`[Low, Medium, High]` counts), in percent.
fn high_share(c: &[usize; 3]) -> f64 {
    let n: usize = c.iter().sum();
    if n == 0 {
        0.0
    } else {
        100.0 * c[2] as f64 / n as f64
    }
}

/// The strict labels per subgoal stage, and per history whether the High share varies more
/// across stages than across operators (labels that follow the stage rather than the
/// operator's skill; a policy asked for High then has few High examples in the stages where
/// the share is low).
fn label_stage_section(md: &mut String, task: &str, histories: &[String], res: &StudyResults) {
    if !res.labels_by_stage.iter().any(|(t, ..)| t == task) {
        return;
    }
    let _ = writeln!(
        md,
        "\n### Strict labels by subgoal stage (largest dataset)\n\n| history | stage | Low | Medium | High | High share |\n| --- | --- | --- | --- | --- | --- |"
    );
    for (t, h, g, c) in &res.labels_by_stage {
        if t == task {
            let _ = writeln!(
                md,
                "| {h} | {g} | {} | {} | {} | {:.0}% |",
                c[0],
                c[1],
                c[2],
                high_share(c)
            );
        }
    }
    let _ = writeln!(md);
    // A High share with its group's name.
    type Share<'a> = (f64, &'a str);
    // (min, max) of the High share over `rows` of history `h`.
    fn spread<'a>(rows: &'a [LabelRow], task: &str, h: &str) -> Option<(Share<'a>, Share<'a>)> {
        rows.iter()
            .filter(|(t, hh, _, c)| t == task && hh == h && c.iter().sum::<usize>() > 0)
            .map(|(_, _, g, c)| (high_share(c), g.as_str()))
            .fold(None, |acc, x| match acc {
                None => Some((x, x)),
                Some((lo, hi)) => Some((
                    if x.0 < lo.0 { x } else { lo },
                    if x.0 > hi.0 { x } else { hi },
                )),
            })
    }
    for h in histories {
        let (Some((slo, shi)), Some((olo, ohi))) = (
            spread(&res.labels_by_stage, task, h),
            spread(&res.labels, task, h),
        ) else {
            continue;
        };
        let follows = if shi.0 - slo.0 > ohi.0 - olo.0 {
            "more across stages than across operators: the labels follow the stage more than the operator"
        } else {
            "more across operators than across stages"
        };
        let _ = writeln!(
            md,
            "- {h} history: High share {:.0}% ({}) to {:.0}% ({}) by stage, {:.0}% ({}) to {:.0}% ({}) by operator; it varies {follows}.",
            slo.0, slo.1, shi.0, shi.1, olo.0, olo.1, ohi.0, ohi.1
        );
    }
    stage_operator_section(md, task, histories, res);
}

/// High shares per stage and operator: whether the labels rank the operators within a stage,
/// where a stage-following label cannot hide it.
fn stage_operator_section(md: &mut String, task: &str, histories: &[String], res: &StudyResults) {
    let rows: Vec<&StageOperatorRow> = res
        .labels_by_stage_operator
        .iter()
        .filter(|r| r.task == task)
        .collect();
    if rows.is_empty() {
        return;
    }
    // Operators: the scripted profiles from best to worst, then any others by name.
    let mut operators: Vec<&str> = rows.iter().map(|r| r.operator.as_str()).collect();
    operators.sort_by_key(|o| {
        let rank = ["expert", "average", "novice"].iter().position(|p| p == o);
        (rank.unwrap_or(3), o.to_string())
    });
    operators.dedup();
    let _ = writeln!(
        md,
        "\n### Strict labels within each stage, by operator (High share, frames)\n"
    );
    let mut head = "| history | stage |".to_string();
    let mut sep = "| --- | --- |".to_string();
    for o in &operators {
        let _ = write!(head, " {o} |");
        sep.push_str(" --- |");
    }
    let _ = writeln!(md, "{head}\n{sep}");
    let share = |h: &str, stage: &str, o: &str| {
        rows.iter()
            .find(|r| r.history == h && r.stage == stage && r.operator == o)
            .map(|r| (high_share(&r.counts), r.counts.iter().sum::<usize>()))
    };
    let mut summaries = Vec::new();
    for h in histories {
        let mut stages: Vec<&str> = rows
            .iter()
            .filter(|r| &r.history == h)
            .map(|r| r.stage.as_str())
            .collect();
        stages.dedup();
        let (mut above, mut compared, mut diff) = (0usize, 0usize, 0.0);
        for stage in &stages {
            let mut row = format!("| {h} | {stage} |");
            for o in &operators {
                match share(h, stage, o) {
                    Some((p, n)) => {
                        let _ = write!(row, " {p:.0}% ({n}) |");
                    }
                    None => row.push_str(" - |"),
                }
            }
            let _ = writeln!(md, "{row}");
            if let (Some((e, _)), Some((n, _))) =
                (share(h, stage, "expert"), share(h, stage, "novice"))
            {
                compared += 1;
                above += usize::from(e > n);
                diff += e - n;
            }
        }
        if compared > 0 {
            summaries.push(format!(
                "- {h} history: the expert's High share is above the novice's in {above} of {compared} stages (by {:+.0} points on average over stages).",
                diff / compared as f64
            ));
        }
    }
    let _ = writeln!(md);
    for line in summaries {
        let _ = writeln!(md, "{line}");
    }
}

/// Frames each operator needs in a stage for the stage to count in the label separation.
const SEPARATION_MIN_FRAMES: usize = 50;

/// Label separation on the scored (held-out) episodes: per estimator, in how many stages
/// (where the expert and the novice both have at least [`SEPARATION_MIN_FRAMES`] frames) the
/// expert's strict High share is above the novice's, and the overall expert / novice ratio.
fn label_separation_section(
    md: &mut String,
    task: &str,
    estimators: &[String],
    res: &StudyResults,
) {
    let rows: Vec<&StageOperatorRow> = res
        .scored_labels_by_stage_operator
        .iter()
        .filter(|r| r.task == task)
        .collect();
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        md,
        "\n### Label separation on the scored episodes (strict labels)\n"
    );
    let _ = writeln!(
        md,
        "| estimator | stages counted (both >= {SEPARATION_MIN_FRAMES} frames) | expert ahead | expert High | novice High | expert / novice |\n| --- | --- | --- | --- | --- | --- |"
    );
    for h in estimators {
        let (ahead, counted) = separation(&rows, h);
        let overall = |o: &str| {
            res.scored_labels
                .iter()
                .find(|r| r.0 == task && &r.1 == h && r.2 == o)
                .map(|r| high_share(&r.3))
        };
        let (e, n) = (overall("expert"), overall("novice"));
        let ratio = match (e, n) {
            (Some(e), Some(n)) if n > 0.0 => format!("{:.2}", e / n),
            _ => "-".into(),
        };
        let p = |x: Option<f64>| x.map_or("-".into(), |x| format!("{x:.0}%"));
        let _ = writeln!(
            md,
            "| {h} | {counted} | {ahead} | {} | {} | {ratio} |",
            p(e),
            p(n)
        );
    }
}

/// `(stages where the expert's High share is above the novice's, stages counted)` for
/// estimator `h`.
fn separation(rows: &[&StageOperatorRow], h: &str) -> (usize, usize) {
    let mut stages: Vec<&str> = rows
        .iter()
        .filter(|r| r.history == h)
        .map(|r| r.stage.as_str())
        .collect();
    stages.sort_unstable();
    stages.dedup();
    let get = |stage: &str, o: &str| {
        rows.iter()
            .find(|r| r.history == h && r.stage == stage && r.operator == o)
            .map(|r| (high_share(&r.counts), r.counts.iter().sum::<usize>()))
    };
    let (mut ahead, mut counted) = (0, 0);
    for st in stages {
        if let (Some((e, ne)), Some((n, nn))) = (get(st, "expert"), get(st, "novice")) {
            if ne >= SEPARATION_MIN_FRAMES && nn >= SEPARATION_MIN_FRAMES {
                counted += 1;
                ahead += usize::from(e > n);
            }
        }
    }
    (ahead, counted)
}

/// The growth `g_large - g_small` of a gap from `[(g_small, var), (g_large, var)]`, with its
/// 95% normal interval (the two sizes' evaluations are independent, so the variances add).
fn growth(gaps: [(f64, f64); 2]) -> (f64, (f64, f64)) {
    let d = gaps[1].0 - gaps[0].0;
    let half = 1.96 * (gaps[0].1 + gaps[1].1).sqrt();
    (d, (d - half, d + half))
}

/// Whether the value-guided gap grows with data: `holds` when the growth's 95% interval lies
/// above zero and value guidance is ahead at the larger size (a negative gap that shrinks is
/// no growing advantage), `does not hold` when the interval lies at or below zero or the gap
/// at the larger size is not positive, else `inconclusive`.
fn gap_growth_verdict(gaps: [(f64, f64); 2], sizes_differ: bool) -> Judged {
    let (_, (lo, hi)) = growth(gaps);
    if !sizes_differ {
        Judged::new(Verdict::DoesNotHold, "does not hold")
    } else if lo > 0.0 && gaps[1].0 > 0.0 {
        Judged::new(Verdict::Holds, "holds")
    } else if hi <= 0.0 || gaps[1].0 <= 0.0 {
        Judged::new(Verdict::DoesNotHold, "does not hold")
    } else {
        Judged::new(Verdict::Inconclusive, "inconclusive (interval spans zero)")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A metrics report whose five paper metrics are `good` (higher is better for MOR,
    /// Sensitivity and Slope; the bumps get `-good`).
    fn metrics_with(good: f64) -> valuerl_metrics::MetricsReport {
        let input = valuerl_metrics::MetricsInput {
            episodes: vec![valuerl_metrics::EpisodeValues::new(vec![0.1, 0.2], true)],
        };
        let mut r =
            valuerl_metrics::compute(&input, &valuerl_metrics::MetricParams::default()).unwrap();
        r.mor = Some(good);
        r.bump_ratio = Some(-good);
        r.bump_magnitude_frames = Some(-good);
        r.error_sensitivity_frames = Some(good);
        r.error_slope_frames = Some(good);
        r
    }

    /// Fewer than five variants give no interval; eight with metrics ordered as their success
    /// hold, ordered against it do not hold, unrelated ones are inconclusive.
    #[test]
    fn correlation_verdict_needs_five_variants_and_clear_intervals() {
        let reports: Vec<valuerl_metrics::MetricsReport> =
            (0..8).map(|i| metrics_with(i as f64)).collect();
        let rows = |success: &dyn Fn(usize) -> f64| -> Vec<(&valuerl_metrics::MetricsReport, f64, Option<f64>)> {
            reports.iter().enumerate().map(|(i, m)| (m, success(i), None)).collect()
        };
        let few = rows(&|i| i as f64);
        let v = correlation_verdict(&few[..3]);
        assert_eq!(v.verdict, Verdict::NotTested);
        assert!(v.text.starts_with("too few variants (3 with"), "{v:?}");
        let v = correlation_verdict(&rows(&|i| i as f64));
        assert_eq!(v.verdict, Verdict::Holds);
        assert!(v.text.starts_with("holds (8 variants: MOR +1.00"), "{v:?}");
        let v = correlation_verdict(&rows(&|i| -(i as f64)));
        assert_eq!(v.verdict, Verdict::DoesNotHold);
        assert!(v.text.starts_with("does not hold"), "{v:?}");
        let zigzag = [3.0, 7.0, 1.0, 5.0, 0.0, 6.0, 2.0, 4.0];
        let v = correlation_verdict(&rows(&|i| zigzag[i]));
        assert_eq!(v.verdict, Verdict::Inconclusive);
        assert!(v.text.starts_with("inconclusive"), "{v:?}");
    }

    /// The smallest detectable improvement: two single-seed 100-episode evaluations at a 20%
    /// base rate detect about 17 points; at 0% over 12 episodes, about 40; seeds that
    /// disagree (a pooled variance above the binomial one) raise it.
    #[test]
    fn detectable_difference_at_80_percent_power() {
        let pooled = |rate: f64, episodes: usize, var: f64| Pooled {
            per_seed: vec![(Some(0), rate)],
            successes: (rate * episodes as f64).round() as usize,
            episodes,
            rate,
            ci: (0.0, 1.0),
            var,
            subgoals: None,
        };
        let p = pooled(0.2, 100, 0.2 * 0.8 / 100.0);
        let d = detectable(&p, &p);
        let k = 1.959_964 + 0.841_621;
        let q: f64 = 0.2 + d;
        assert!((d - k * (0.0016 + q * (1.0 - q) / 100.0).sqrt()).abs() < 1e-6);
        assert!((0.16..0.19).contains(&d), "{d}");
        let zero = pooled(0.0, 12, 0.0);
        assert!((0.35..0.45).contains(&detectable(&zero, &zero)));
        let spread = pooled(0.2, 100, 4.0 * 0.0016);
        assert!(detectable(&spread, &spread) > d + 0.1);
    }

    /// Short holds when best with clear intervals on 3 of the 5 metrics; overlapping
    /// intervals make it inconclusive.
    #[test]
    fn table1_verdict_needs_a_clear_majority() {
        let report = |mor: f64, br: f64| {
            let input = valuerl_metrics::MetricsInput {
                episodes: vec![valuerl_metrics::EpisodeValues::new(vec![0.1, 0.2], true)],
            };
            let mut r = valuerl_metrics::compute(&input, &valuerl_metrics::MetricParams::default())
                .unwrap();
            r.mor = Some(mor);
            r.bump_ratio = Some(br);
            r.bump_magnitude_frames = Some(br);
            r.error_sensitivity_frames = Some(mor);
            r.error_slope_frames = Some(mor);
            r
        };
        let ci = |lo: f64, hi: f64| MetricCi {
            mor: Some((lo, hi)),
            bump_ratio: Some((lo, hi)),
            bump_magnitude_frames: Some((lo, hi)),
            error_sensitivity_frames: Some((lo, hi)),
            error_slope_frames: Some((lo, hi)),
            ..MetricCi::default()
        };
        // Short: high MOR-like metrics with intervals above the others, but also higher
        // (worse) bumps: it wins MOR, Sensitivity and Slope (3 of 5).
        let rows = vec![
            ("none".to_string(), ci(0.1, 0.2), report(0.15, 0.15)),
            ("short".to_string(), ci(0.8, 0.9), report(0.85, 0.85)),
            ("long".to_string(), ci(0.3, 0.4), report(0.35, 0.35)),
        ];
        let (v, lines) = table1_verdict(&rows);
        assert_eq!(v, Judged::new(Verdict::Holds, "holds"), "{lines:?}");
        assert_eq!(lines.len(), 5);
        // The same point estimates with overlapping intervals: inconclusive.
        let rows: Vec<_> = rows
            .into_iter()
            .map(|(h, _, m)| (h, ci(0.0, 1.0), m))
            .collect();
        let v = table1_verdict(&rows).0;
        assert_eq!(v.verdict, Verdict::Inconclusive);
        assert!(v.text.starts_with("inconclusive"), "{v:?}");
    }

    #[test]
    fn a_difference_holds_only_when_its_interval_clears_zero() {
        // 200 trials each at 14% vs 5%: difference +9 points, sd sqrt(.14*.86/200 +
        // .05*.95/200) = 2.9 points, so the interval is about [+3, +15].
        let e = |p: f64| (p, p * (1.0 - p) / 200.0);
        let v = difference_verdict(e(0.14), e(0.05), 100.0, 0);
        assert_eq!(
            v,
            Judged::new(Verdict::Holds, "holds, difference +9 [+3, +15]")
        );
        let v = difference_verdict(e(0.05), e(0.14), 100.0, 0);
        assert_eq!(v.verdict, Verdict::DoesNotHold);
        assert!(v.text.starts_with("does not hold"), "{v:?}");
        // 12% vs 11%: noise.
        let v = difference_verdict(e(0.12), e(0.11), 100.0, 0);
        assert_eq!(v.verdict, Verdict::Inconclusive);
        assert!(v.text.starts_with("inconclusive"), "{v:?}");
        // Two intervals that overlap can still give a difference clear of zero: 20% [15, 26]
        // vs 12% [8, 17] (Wilson) overlap, but the difference is +8 [+1, +15].
        assert_eq!(
            difference_verdict(e(0.20), e(0.12), 100.0, 0).verdict,
            Verdict::Holds
        );
    }

    /// The summary counts the findings by their typed verdict, whatever their text says.
    #[test]
    fn the_summary_counts_typed_verdicts() {
        let f = |v: Verdict, claim: &str| {
            Finding::new(
                "chip-insertion",
                claim,
                Judged::new(v, "holds: a text that misleads"),
            )
        };
        let findings = [
            f(Verdict::Holds, "a: b"),
            f(Verdict::Inconclusive, "c"),
            f(Verdict::Inconclusive, "d"),
            f(Verdict::NotTested, "e"),
        ];
        let s = summary(Path::new("r"), &findings);
        assert!(
            s.ends_with("findings: 1 hold, 0 do not hold, 2 inconclusive, 1 not tested (listed in the report's Findings section)"),
            "{s}"
        );
        assert_eq!(
            findings[0].to_string(),
            "chip-insertion: a: b: holds: a text that misleads"
        );
    }

    #[test]
    fn gap_growth_needs_its_interval_above_zero() {
        // 200 trials per policy: gaps +0 and +1 points (rates near 10%) are noise.
        let v = |p: f64| 2.0 * p * (1.0 - p) / 200.0;
        assert_eq!(
            gap_growth_verdict([(0.0, v(0.1)), (0.01, v(0.1))], true),
            Judged::new(Verdict::Inconclusive, "inconclusive (interval spans zero)")
        );
        // +0 -> +30 points at the same variance: the interval is about +-8.3 points.
        assert_eq!(
            gap_growth_verdict([(0.0, v(0.1)), (0.3, v(0.1))], true),
            Judged::new(Verdict::Holds, "holds")
        );
        let (d, (lo, hi)) = growth([(0.0, v(0.1)), (0.3, v(0.1))]);
        assert!(
            (d - 0.3).abs() < 1e-12 && (hi - lo - 2.0 * 1.96 * (2.0 * v(0.1)).sqrt()).abs() < 1e-12
        );
        // A gap that stays negative, or clearly shrinks, does not hold.
        assert_eq!(
            gap_growth_verdict([(-0.3, v(0.1)), (-0.05, v(0.1))], true),
            Judged::new(Verdict::DoesNotHold, "does not hold")
        );
        assert_eq!(
            gap_growth_verdict([(0.3, v(0.1)), (0.0, v(0.1))], true),
            Judged::new(Verdict::DoesNotHold, "does not hold")
        );
        assert_eq!(
            gap_growth_verdict([(0.0, 0.0), (0.3, 0.0)], false),
            Judged::new(Verdict::DoesNotHold, "does not hold")
        );
    }
}
