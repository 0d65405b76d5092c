//! `fieldcal analyze`: batch analysis of recordings, grouped by trial kind and robot.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use fieldcal_analysis::discovery::{Confounded, Criteria};
use fieldcal_analysis::laser::FindingOut;
use fieldcal_analysis::laser::{self, LaserAnalysis, LaserOptions};
use fieldcal_analysis::initial_pose::{self, Geometry, InitialPoseAnalysis};
use fieldcal_analysis::measured::{Table, TableKind};
use fieldcal_analysis::odometry::table::StraightTableAnalysis;
use fieldcal_analysis::odometry::{self, OdometryAnalysis};
use fieldcal_ingest::read::read_file;
use fieldcal_ingest::trial::{TrialKind, TrialMetadata, METADATA_NAME};

/// Kind and robot of a recording, from its metadata (the messages are not decoded).
fn kind_of(path: &Path) -> Result<(TrialKind, String)> {
    let contents = read_file(path, |_| {}).with_context(|| format!("reading {}", path.display()))?;
    let md = contents.metadata_named(METADATA_NAME).with_context(|| format!("{}: no fieldcal.trial metadata", path.display()))?;
    let md = TrialMetadata::from_map(md).with_context(|| format!("{}", path.display()))?;
    Ok((md.kind, md.robot))
}

pub fn analyze(files: &[PathBuf], out: &Path, json: bool) -> Result<ExitCode> {
    let mut groups: BTreeMap<(String, String), Vec<PathBuf>> = BTreeMap::new();
    let mut straight_tables = Vec::new();
    let mut pose_tables = Vec::new();
    for f in files {
        if f.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv")) {
            let t = Table::read(f)?;
            match t.kind() {
                Some(TableKind::OdometryStraight) => straight_tables.push((f.clone(), t)),
                Some(TableKind::InitialPoseSingle | TableKind::InitialPoseCombined) => pose_tables.push((f.clone(), t)),
                None => bail!("{}: not a table fieldcal analyses (known: the DTU straight-run table and the DTU initial-pose tables; columns are {:?})", f.display(), t.df.get_column_names()),
            }
            continue;
        }
        let (kind, robot) = kind_of(f)?;
        groups.entry((kind.as_str().to_string(), robot)).or_default().push(f.clone());
    }
    let mut analyses: Vec<serde_json::Value> = Vec::new();
    let mut texts = Vec::new();
    for (path, t) in &straight_tables {
        let a = odometry::table::analyze(t)?;
        texts.push(render_straight_table(&a, path));
        analyses.push(serde_json::to_value(&a)?);
    }
    if !pose_tables.is_empty() {
        let mut drives = Vec::new();
        for (path, t) in &pose_tables {
            drives.extend(initial_pose::read_drives(t, path)?);
        }
        let a = initial_pose::analyze(drives, pose_tables.iter().map(|(p, _)| p.display().to_string()).collect(), Geometry::default(), &Criteria::default())?;
        texts.push(render_initial_pose(&a));
        analyses.push(serde_json::to_value(&a)?);
    }
    for ((kind, robot), paths) in &groups {
        let (doc, text) = run_group(kind, robot, paths, out)?;
        texts.push(text);
        analyses.push(doc);
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "analyses": analyses }))?);
    } else {
        for t in texts {
            print!("{t}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Analyse one (kind, robot) group of recordings: tables, findings.json and report.txt into
/// `out/ROBOT-KIND/`; returns the JSON document and the text report.
pub fn run_group(kind: &str, robot: &str, paths: &[PathBuf], out: &Path) -> Result<(serde_json::Value, String)> {
    let started = Instant::now();
    match kind {
        "laser_box" => {
            eprintln!("analysing {} laser_box recording(s) of {robot}: extracting beams, searching the effect catalogue, comparing compensations…", paths.len());
            let (mut a, tables) = laser::analyze(paths, &LaserOptions::default())?;
            let dir = out.join(format!("{robot}-laser_box"));
            a.header.tables = laser::report::write_tables(&tables, &dir)?;
            let scans: usize = a.header.recordings.iter().map(|r| r.scans).sum();
            eprintln!("  done in {:.1} s ({} scans, {} beams); tables in {}", started.elapsed().as_secs_f64(), scans, tables.beams.len(), dir.display());
            a.header.tables.insert("report".into(), dir.join("report.txt").display().to_string());
            let text = render_laser(&a);
            finish(&dir, &a, text)
        }
        "odometry_runs" => {
            eprintln!("analysing {} odometry_runs recording(s) of {robot}: extracting runs, searching the effect catalogue…", paths.len());
            let mut a = odometry::analyze(paths, &Criteria::default())?;
            let dir = out.join(format!("{robot}-odometry_runs"));
            a.header.tables = odometry::write_tables(&a, &dir)?;
            eprintln!("  done in {:.1} s ({} runs); tables in {}", started.elapsed().as_secs_f64(), a.runs.len(), dir.display());
            a.header.tables.insert("report".into(), dir.join("report.txt").display().to_string());
            let text = render_odometry(&a);
            finish(&dir, &a, text)
        }
        other => bail!("analysis of `{other}` trials is not implemented yet ({} recording(s) of {robot}); laser_box and odometry_runs are", paths.len()),
    }
}

/// Write findings.json and report.txt beside the tables; the document and text as returned.
fn finish(dir: &Path, analysis: &impl serde::Serialize, text: String) -> Result<(serde_json::Value, String)> {
    std::fs::write(dir.join("findings.json"), serde_json::to_vec_pretty(analysis)?)?;
    std::fs::write(dir.join("report.txt"), &text)?;
    Ok((serde_json::to_value(analysis)?, text))
}

/// Kind and robot of a recording (for grouping), from its metadata.
pub fn recording_kind(path: &Path) -> Result<(String, String)> {
    kind_of(path).map(|(k, r)| (k.as_str().to_string(), r))
}

fn mm(m: f64) -> String {
    format!("{:.2} mm", m * 1e3)
}

fn render_laser(a: &LaserAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "laser_box analysis of {} ({} recording(s), {} poses, engine {})", a.header.robot, a.header.recordings.len(), a.header.baseline.groups, a.header.engine_version);
    let _ = writeln!(s, "  baseline: {} — held-out RMS {}", a.header.baseline.model, mm(a.header.baseline.heldout_rms_m));
    s.push_str(&render_findings(&a.header.findings, &a.header.confounded, &a.header.criteria));
    let h = &a.compensation.heldout_rms_m;
    let _ = writeln!(s, "  compensation, held-out RMS ({}): none {}, fixed {}, flexible {}, physical model {}", a.compensation.validation, mm(h["none"]), mm(h["fixed"]), mm(h["flexible"]), mm(h["model"]));
    for r in &a.ransac {
        let _ = writeln!(s, "  RANSAC wall fits, {:<9} {} fits: |angle error| {:.3}° (RMS {:.3}°), offset {}", r.compensation, r.fits, r.mean_abs_angle_error_deg, r.rms_angle_error_deg, mm(r.mean_offset_error_m));
    }
    let g = &a.signatures;
    let _ = writeln!(s, "  DTU signatures: mean offset right half (θ<0) {}, left half {}, near 0° {}, bend (30–60° minus 0°) {}, averaging gain {:.2} %", mm(g.right_half_offset_m), mm(g.left_half_offset_m), mm(g.offset_near_0deg_m), mm(g.bend_m), g.averaging_gain_pct);
    for h in &a.hypotheses {
        let _ = writeln!(s, "  hypothesis \"{}\": {}", h.claim, h.verdict);
    }
    if let Some(av) = a.averaging.first() {
        let _ = writeln!(s, "  averaging ({} poses with ≥ 20 scans): e.g. {}: single {} vs averaged {} ({:.2} %); noise {} is all averaging removes, the systematic {} stays", a.averaging.len(), av.pose, mm(av.single_rms_m), mm(av.averaged_rms_m), av.gain_pct, mm(av.noise_sd_m), mm(av.systematic_rms_m));
    }
    s
}

fn render_odometry(a: &OdometryAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "odometry_runs analysis of {} ({} recording(s), {} runs, engine {})", a.header.robot, a.header.recordings.len(), a.header.baseline.groups, a.header.engine_version);
    let _ = writeln!(s, "  baseline: {} — held-out RMS {:.1} mm (end position, heading × 1 m)", a.header.baseline.model, a.header.baseline.heldout_rms_m * 1e3);
    for p in &a.percentage_method {
        let _ = writeln!(s, "  DTU percentage method, {:?} {} m ({} runs): mean along-track error {:+.1} cm → compensation {:.3} % [{:.3}, {:.3}]", p.direction, p.commanded_m, p.runs, p.mean_along_error_m * 100.0, p.compensation_pct, p.ci95_pct[0], p.ci95_pct[1]);
    }
    s.push_str(&render_findings(&a.header.findings, &a.header.confounded, &a.header.criteria));
    for u in &a.unobservable {
        let _ = writeln!(s, "  NOT OBSERVABLE with this design: {} ({})", u.effect, u.reason);
    }
    s
}

fn cm(m: f64) -> String {
    format!("{:+.1} cm", m * 100.0)
}

fn render_straight_table(a: &StraightTableAnalysis, path: &Path) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "straight-run table {} ({} rows, engine {})", path.display(), a.rows.len(), a.header.engine_version);
    for r in &a.rows {
        let _ = writeln!(s, "  {:<8} {:>4} m, compensation {:>5.3} %: along-track {} ± {:.1} cm (n {}) → implies odometry over-report {:.2} %", format!("{:?}", r.direction).to_lowercase(), r.commanded_m, r.compensation_pct, cm(r.along_error_m), r.mean_sd_m * 100.0, r.n_runs, r.implied_scale_pct);
    }
    let p = &a.percentage_model;
    let ex: Vec<String> = p.exact.iter().map(|q| format!("{} {:.3} % [{:.3}, {:.3}]", q.key, q.value, q.ci95[0], q.ci95[1])).collect();
    let _ = writeln!(s, "  percentage model (report: forward {:.3} %, backward {:.3} %; exact from the same rows: {}):", p.report_forward_pct, p.report_backward_pct, ex.join(", "));
    for q in &p.predictions {
        let _ = writeln!(s, "    predicts {:?} {} m: {} [{}, {}], measured {} (z {:.1})", q.direction, q.commanded_m, cm(q.predicted_along_error_m), cm(q.pi95_m[0]), cm(q.pi95_m[1]), cm(q.measured_along_error_m), q.z);
    }
    for m in &a.models {
        let res: Vec<String> = m.residuals_m.iter().map(|r| cm(*r)).collect();
        let _ = writeln!(s, "  model {:<55} χ² {:>8.1} / {} dof {}; residuals {}", m.effects.join(" + "), m.chi2, m.dof, if m.fits_all_rows { "FITS" } else { "misfits" }, res.join(" "));
    }
    if let Some(m) = &a.extended_model {
        let params: Vec<String> = m.params.iter().map(|q| format!("{} {:.3} [{:.3}, {:.3}]", q.key, q.value, q.ci95[0], q.ci95[1])).collect();
        let _ = writeln!(s, "  extended model {}: {}", m.effects.join(" + "), params.join(", "));
        for q in &m.heldout {
            let _ = writeln!(s, "    predicts (held out) {} m: {} [{}, {}], measured {}", q.commanded_m, cm(q.predicted_along_error_m), cm(q.pi95_m[0]), cm(q.pi95_m[1]), cm(q.measured_along_error_m));
        }
    }
    for u in &a.unobservable {
        let _ = writeln!(s, "  NOT OBSERVABLE with this table: {} ({})", u.effect, u.reason);
    }
    let _ = writeln!(s, "  verdict: {}", a.verdict);
    s
}

fn render_initial_pose(a: &InitialPoseAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(s, "initial-pose tables ({} drives of {:.1} m, {:.1} cm lateral per degree, engine {})", a.drives.len(), a.geometry.goal_m[0] - a.geometry.start_m[0], a.offset_per_deg_m * 100.0, a.header.engine_version);
    s.push_str(&render_findings(&a.header.findings, &a.header.confounded, &a.header.criteria));
    if let Some(f) = &a.fusion {
        let p: Vec<String> = f.predicted_rms_m.iter().map(|(k, v)| format!("{k} {:.1} cm", v * 100.0)).collect();
        let r: Vec<String> = f.replayed_rms_m.iter().map(|(k, v)| format!("{k} {:.1} cm", v * 100.0)).collect();
        let _ = writeln!(s, "  predicted lateral RMS: {}", p.join(", "));
        let _ = writeln!(s, "  replayed on the mean-table drives: {}", r.join(", "));
    }
    let _ = writeln!(s, "  {}", a.x_offsets);
    let _ = writeln!(s, "  verdict: {}", a.verdict);
    s
}

/// Findings and confounded effects, as both domains print them.
fn render_findings(findings: &[FindingOut], confounded: &[Confounded], c: &Criteria) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    if findings.is_empty() {
        let _ = writeln!(s, "  findings: none — no catalogue effect improves held-out error enough (gain ≥ {} %, z ≥ {}, ΔBIC ≤ {})", c.min_gain_pct, c.min_z, c.max_delta_bic);
    }
    for f in findings {
        let params: Vec<String> = f.parameters.iter().map(|(k, v)| format!("{k} = {v:.5} [{:.5}, {:.5}]", f.ci95[k][0], f.ci95[k][1])).collect();
        let _ = writeln!(s, "  FOUND {}: {}", f.effect, params.join(", "));
        let _ = writeln!(s, "        {}", f.cause);
        let _ = writeln!(s, "        evidence: {}", f.evidence);
    }
    for k in confounded {
        let _ = writeln!(s, "  CANNOT SEPARATE {}: {}; to tell them apart: {}", k.effects.join(" / "), k.reason, k.separate_by);
    }
    s
}
