//! `fieldcal analyze`: batch analysis of recordings and published tables, grouped by the
//! registry (recordings by trial kind and robot, CSV tables by their columns).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Result;
use fieldcal_analysis::domain::{
    group_inputs, human_bytes, run_group, CsvTables, GroupAnalysis, Input, Registry,
};
use fieldcal_ingest::recording::Given;

pub fn analyze(
    reg: &Registry,
    files: &[PathBuf],
    given: Option<&Given>,
    out: &Path,
    json: bool,
    csv: CsvTables,
) -> Result<ExitCode> {
    let groups = group_inputs(reg, files, given)?;
    let mut done: Vec<GroupAnalysis> = Vec::new();
    for (kind, tables) in &groups.tables {
        done.push(run_group(
            reg,
            kind,
            reg.table_robot(kind),
            Input::Tables(tables),
            out,
            csv,
        )?);
    }
    for ((kind, robot), paths) in &groups.recordings {
        done.push(run_group(
            reg,
            kind,
            robot,
            Input::Recordings(paths),
            out,
            csv,
        )?);
    }
    if done.len() > 1 {
        let total: u64 = done.iter().map(|g| g.bytes_written).sum();
        eprintln!(
            "{} group(s) analysed; {} written to {}",
            done.len(),
            human_bytes(total),
            out.display()
        );
    }
    if json {
        let analyses: Vec<&serde_json::Value> = done.iter().map(|g| &g.document).collect();
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "analyses": analyses }))?
        );
    } else {
        for g in &done {
            print!("{}", g.text);
        }
    }
    Ok(ExitCode::SUCCESS)
}
