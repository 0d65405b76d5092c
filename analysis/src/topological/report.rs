//! The topological analysis in words, plots and tidy tables.

use std::fmt::Write;

use polars::prelude::*;

use super::{Config, Outcome, TopologicalAnalysis, TopologicalData};
use crate::domain::{NamedTable, Plot, ReportSection, Series};
use crate::Result;

fn pct(v: f64) -> String {
    if v.is_finite() {
        format!("{:.1} %", v * 100.0)
    } else {
        "–".into()
    }
}

/// The text report of `fieldcal analyze`.
pub fn render(a: &TopologicalAnalysis) -> String {
    let mut s = String::new();
    let h = &a.header;
    let _ = writeln!(
        s,
        "{}: {} nodes, {} panoramas ({} px wide), {} images, {} update triggers (engine {})",
        h.kind,
        a.nodes.len(),
        a.panoramas,
        a.panorama_width_px,
        a.images,
        a.triggers,
        h.engine_version
    );
    let st = &a.settings;
    let _ = writeln!(
        s,
        "  IMA {}x{} px, {} slots, ε_M {}, ε_φ {}, zoom ρ_in {} (ρ_out {:.4}), update every {} m or {}°, CLAHE {}",
        st.ima_w,
        st.ima_h,
        st.slots,
        st.epsilon_m,
        st.epsilon_phi,
        st.zoom_rho,
        super::ima::rho_out(st.zoom_rho),
        st.update_every_m,
        st.update_every_deg,
        if st.clahe { "on" } else { "off" }
    );
    let _ = writeln!(
        s,
        "\nErrors per configuration (update steps = the IMA gave a destination):"
    );
    let _ = writeln!(
        s,
        "  {:<36} {:<22} {:>8} {:>7} {:>9} {:>8}  error rate (95 %)",
        "runs", "configuration", "triggers", "updates", "adjacent", "distant"
    );
    for c in &a.stats {
        let _ = writeln!(
            s,
            "  {:<36} {:<22} {:>8} {:>7} {:>9} {:>8}  {} ({} – {})",
            c.runs,
            c.config.label(),
            c.triggers,
            c.update_steps,
            c.errors_adjacent,
            c.errors_distant,
            pct(c.error_rate),
            pct(c.error_rate_ci95[0]),
            pct(c.error_rate_ci95[1])
        );
    }
    let _ = writeln!(s, "\nPaired (same steps, exact McNemar):");
    for p in &a.paired {
        let _ = writeln!(
            s,
            "  {}: {} vs {}: {} steps, wrong only in the first {}, only in the second {}, p {:.3}",
            p.runs, p.a, p.b, p.steps, p.a_only_wrong, p.b_only_wrong, p.p_value
        );
    }
    let _ = writeln!(s, "\nThe seed's tables 4–6 beside this trial:");
    for p in &a.published {
        let sim = match &p.simulated {
            Some(c) => format!(
                "{} errors in {} updates ({}), Fisher p {:.3}",
                c.errors_total,
                c.update_steps,
                pct(c.error_rate),
                p.p_value.unwrap_or(f64::NAN)
            ),
            None => "no matching runs in this trial".into(),
        };
        let _ = writeln!(
            s,
            "  table {} {:<38} published {} in {} ({}); here {}",
            p.table,
            p.case,
            p.published_errors,
            p.published_steps,
            pct(p.published_rate),
            sim
        );
    }
    let c = &a.compass;
    let _ = writeln!(
        s,
        "\nVisual compass at the right node (MATCH > ε_φ): {} steps, error {:+.2}° (95 % {:+.2} to {:+.2}), SD {:.2}°, {} within ±10°",
        c.n,
        c.mean_error_deg,
        c.ci95_deg[0],
        c.ci95_deg[1],
        c.sd_deg,
        pct(c.within_10deg)
    );
    for sp in &a.spins {
        let _ = writeln!(
            s,
            "  spin (segment {}): {} turns, compass within ±{:.1}°; odometry heading error after each turn: {}",
            sp.segment,
            sp.turns,
            sp.compass_max_abs_error_deg,
            sp.odometry_error_per_turn_deg
                .iter()
                .map(|v| format!("{v:+.1}°"))
                .collect::<Vec<_>>()
                .join(" ")
        );
    }
    if !a.failures_by_node.is_empty() {
        let worst: Vec<String> = a
            .failures_by_node
            .iter()
            .take(3)
            .filter(|f| f.2 > 0)
            .map(|f| format!("node {} {} of {}", f.0, f.2, f.1))
            .collect();
        if !worst.is_empty() {
            let _ = writeln!(
                s,
                "  most failures (with zoom and Markov): {}",
                worst.join(", ")
            );
        }
    }
    if h.findings.is_empty() {
        let _ = writeln!(s, "\nFindings: none (the compass agrees with the reference heading within its resolution).");
    } else {
        let _ = writeln!(s, "\nFindings:");
        for f in &h.findings {
            let _ = writeln!(s, "  {}: {}\n    {}", f.effect, f.cause, f.evidence);
        }
    }
    for r in &h.recordings {
        for k in &r.skipped {
            let _ = writeln!(s, "  skipped ({}): {k}", r.trial_id);
        }
    }
    s
}

/// The report section: the error counts in words, the compass and the zoom curves.
pub fn section(a: &TopologicalAnalysis, data: &TopologicalData) -> ReportSection {
    let best = Config {
        zoom: true,
        markov: true,
    };
    let mut paragraphs = Vec::new();
    for c in a
        .stats
        .iter()
        .filter(|c| c.config == best && c.update_steps > 0)
    {
        paragraphs.push(format!(
            "{}: {} update steps, {} wrong ({} adjacent, {} distant) with zoom and Markov update — an error rate of {} (95 % {} – {}).",
            c.runs, c.update_steps, c.errors_total, c.errors_adjacent, c.errors_distant,
            pct(c.error_rate), pct(c.error_rate_ci95[0]), pct(c.error_rate_ci95[1])
        ));
    }
    for p in a.paired.iter().filter(|p| p.steps > 0) {
        paragraphs.push(format!(
            "{}: {} against {} on the same {} steps: {} wrong only in the first, {} only in the second (exact p {:.3}).",
            p.runs, p.a, p.b, p.steps, p.a_only_wrong, p.b_only_wrong, p.p_value
        ));
    }
    let c = &a.compass;
    paragraphs.push(if a.header.findings.is_empty() {
        format!("The visual compass reads the reference heading to {:+.2}° on average (95 % {:+.2} to {:+.2}°, SD {:.2}°, {} steps): no offset.", c.mean_error_deg, c.ci95_deg[0], c.ci95_deg[1], c.sd_deg, c.n)
    } else {
        a.header
            .findings
            .iter()
            .map(|f| format!("{} {}", f.cause, f.evidence))
            .collect::<Vec<_>>()
            .join(" ")
    });
    let mut plots = Vec::new();
    for sp in &a.spins {
        plots.push(Plot {
            id: format!("plot-topological-spin-{}", sp.segment),
            title: format!(
                "Fig. 12: heading error turning in place ({} turns)",
                sp.turns
            ),
            x_label: "true turn (deg, clockwise)".into(),
            y_label: "heading error (deg)".into(),
            series: vec![
                Series::Points {
                    name: "visual compass".into(),
                    color: "#1f77b4".into(),
                    pts: sp
                        .series
                        .iter()
                        .filter(|p| p.1.is_finite())
                        .map(|p| (p.0, p.1))
                        .collect(),
                },
                Series::Line {
                    name: "odometry".into(),
                    color: "#d62728".into(),
                    pts: sp.series.iter().map(|p| (p.0, p.2)).collect(),
                },
            ],
        });
    }
    if !data.sweeps.is_empty() {
        let pts = |f: &dyn Fn(&super::SweepRow) -> f64| -> Vec<(f64, f64)> {
            data.sweeps
                .iter()
                .filter(|r| r.along_view_m.is_finite())
                .map(|r| (r.along_view_m, f(r)))
                .collect()
        };
        plots.push(Plot {
            id: "plot-topological-zoom".into(),
            title: "IMA output against the displacement along the view, own node".into(),
            x_label: "displacement towards the scene (m)".into(),
            y_label: "IMA output".into(),
            series: vec![
                Series::Points {
                    name: "no zoom".into(),
                    color: "#7f7f7f".into(),
                    pts: pts(&|r| r.match_plain),
                },
                Series::Points {
                    name: "zoom in".into(),
                    color: "#2ca02c".into(),
                    pts: pts(&|r| r.match_zoom_in),
                },
                Series::Points {
                    name: "zoom out".into(),
                    color: "#ff7f0e".into(),
                    pts: pts(&|r| r.match_zoom_out),
                },
            ],
        });
    }
    ReportSection {
        title: "Topological localization — panoramas, zoom, compass, Markov update".into(),
        paragraphs,
        plots,
    }
}

/// The `steps` table (one row per update trigger and configuration) and the `sweeps` table
/// (one row per run image against its true node's panorama).
pub fn named_tables(data: &TopologicalData) -> Result<Vec<NamedTable>> {
    let r = &data.steps;
    let id = |i: usize| data.nodes.get(i).map_or_else(String::new, |n| n.id.clone());
    let outcome = |o: Outcome| match o {
        Outcome::Correct => "correct",
        Outcome::Adjacent => "adjacent",
        Outcome::Distant => "distant",
    };
    let top = |k: usize| -> Vec<Option<String>> {
        r.iter()
            .map(|x| {
                let n = x.top_matches[k].0;
                (n != usize::MAX).then(|| id(n))
            })
            .collect()
    };
    let top_v = |k: usize| -> Vec<f64> { r.iter().map(|x| x.top_matches[k].1).collect() };
    let steps = df!(
        "trial" => r.iter().map(|x| x.trial as u32).collect::<Vec<_>>(),
        "segment" => r.iter().map(|x| x.segment).collect::<Vec<_>>(),
        "route" => r.iter().map(|x| x.route.clone()).collect::<Vec<_>>(),
        "off_centre_m" => r.iter().map(|x| x.off_centre_m).collect::<Vec<_>>(),
        "zoom" => r.iter().map(|x| x.config.zoom).collect::<Vec<_>>(),
        "markov" => r.iter().map(|x| x.config.markov).collect::<Vec<_>>(),
        "step" => r.iter().map(|x| x.step as u32).collect::<Vec<_>>(),
        "stamp_ns" => r.iter().map(|x| x.stamp_ns).collect::<Vec<_>>(),
        "true_x_m" => r.iter().map(|x| x.true_x_m).collect::<Vec<_>>(),
        "true_y_m" => r.iter().map(|x| x.true_y_m).collect::<Vec<_>>(),
        "true_heading_deg" => r.iter().map(|x| x.true_heading_deg).collect::<Vec<_>>(),
        "true_node" => r.iter().map(|x| id(x.true_node)).collect::<Vec<_>>(),
        "true_node_distance_m" => r.iter().map(|x| x.true_node_distance_m).collect::<Vec<_>>(),
        "updated" => r.iter().map(|x| x.updated).collect::<Vec<_>>(),
        "estimated_node" => r.iter().map(|x| id(x.estimated_node)).collect::<Vec<_>>(),
        "estimated_to_true_m" => r.iter().map(|x| x.estimated_to_true_m).collect::<Vec<_>>(),
        "outcome" => r.iter().map(|x| outcome(x.outcome)).collect::<Vec<_>>(),
        "match" => r.iter().map(|x| x.match_value).collect::<Vec<_>>(),
        "top1_node" => top(0),
        "top1_match" => top_v(0),
        "top2_node" => top(1),
        "top2_match" => top_v(1),
        "top3_node" => top(2),
        "top3_match" => top_v(2),
        "activity" => r.iter().map(|x| x.activity).collect::<Vec<_>>(),
        "destinations" => r.iter().map(|x| x.destinations as u32).collect::<Vec<_>>(),
        "heading_reset" => r.iter().map(|x| x.heading_reset).collect::<Vec<_>>(),
        "estimated_heading_deg" => r.iter().map(|x| x.estimated_heading_deg).collect::<Vec<_>>(),
        "odometry_heading_deg" => r.iter().map(|x| x.odometry_heading_deg).collect::<Vec<_>>(),
        "heading_error_deg" => r.iter().map(|x| x.heading_error_deg).collect::<Vec<_>>(),
        "odometry_heading_error_deg" => r.iter().map(|x| x.odometry_heading_error_deg).collect::<Vec<_>>()
    )
    .map_err(|e| crate::domain::table_error("steps", e))?;
    let w = &data.sweeps;
    let sweeps = df!(
        "trial" => w.iter().map(|x| x.trial as u32).collect::<Vec<_>>(),
        "segment" => w.iter().map(|x| x.segment).collect::<Vec<_>>(),
        "step" => w.iter().map(|x| x.step as u32).collect::<Vec<_>>(),
        "node" => w.iter().map(|x| id(x.node)).collect::<Vec<_>>(),
        "displacement_m" => w.iter().map(|x| x.displacement_m).collect::<Vec<_>>(),
        "along_view_m" => w.iter().map(|x| x.along_view_m).collect::<Vec<_>>(),
        "depth_m" => w.iter().map(|x| x.depth_m).collect::<Vec<_>>(),
        "zoom_rho" => w.iter().map(|x| x.zoom_rho).collect::<Vec<_>>(),
        "match_plain" => w.iter().map(|x| x.match_plain).collect::<Vec<_>>(),
        "match_zoom_in" => w.iter().map(|x| x.match_zoom_in).collect::<Vec<_>>(),
        "match_zoom_out" => w.iter().map(|x| x.match_zoom_out).collect::<Vec<_>>()
    )
    .map_err(|e| crate::domain::table_error("sweeps", e))?;
    Ok(vec![
        NamedTable {
            name: "topological_steps".into(),
            df: steps,
        },
        NamedTable {
            name: "topological_sweeps".into(),
            df: sweeps,
        },
    ])
}
