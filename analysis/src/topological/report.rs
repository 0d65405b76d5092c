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
    if let Some(g) = &a.gyro {
        let _ = writeln!(
            s,
            "\nOdometry heading against the compass ({} trusted readings in {} runs, {} dropped, residual SD {:.2}°):",
            g.n, g.runs, g.dropped, g.residual_sd_deg
        );
        for p in &g.params {
            let _ = writeln!(
                s,
                "  {} {} {:+.4} (95 % {:+.4} to {:+.4}){}{}",
                p.effect,
                p.key,
                p.value,
                p.ci95[0],
                p.ci95[1],
                if p.separable {
                    ""
                } else {
                    ", not separable from another term in these runs"
                },
                if p.found { ": found" } else { "" }
            );
        }
        let _ = writeln!(
            s,
            "  held out by run: {:.2}° → {:.2}° RMS",
            g.heldout_rms_before_deg, g.heldout_rms_after_deg
        );
    }
    if let Some(l) = &a.light {
        let _ = writeln!(
            s,
            "\nLight of the runs against the map's ({} trusted steps, {} dropped): {:+.1} % (95 % {:+.1} to {:+.1} %)",
            l.n, l.dropped, l.gain * 100.0, l.ci95[0] * 100.0, l.ci95[1] * 100.0
        );
    }
    let r = &a.recommended;
    let opt = |v: Option<f64>| v.map_or("–".to_string(), |v| format!("{v:.2}"));
    let _ = writeln!(
        s,
        "Recommended by this trial: ε_M {} (own node above it {}, wrong nodes {}; {} triggers), ε_φ {} ({} of {} compass readings within ±10°), zoom ρ {} (unbroken sweeps: {})",
        opt(r.epsilon_m), pct(r.epsilon_m_tpr), pct(r.epsilon_m_fpr), r.triggers,
        opt(r.epsilon_phi), pct(r.epsilon_phi_within_10deg), r.compass_readings, opt(r.zoom_rho),
        r.zoom_unbroken.iter().map(|(rho, ok, n)| format!("ρ {rho} {ok}/{n}")).collect::<Vec<_>>().join(", ")
    );
    if let Some(hs) = &a.height {
        let _ = writeln!(
            s,
            "Camera height of the runs against the map's ({} trusted steps, {} dropped): scene {:+.2} rows lower, {:+.3} m (95 % {:+.3} to {:+.3} m)",
            hs.n, hs.dropped, hs.shift_px, hs.dz_m, hs.ci95[0], hs.ci95[1]
        );
    }
    for d in &a.doors {
        let _ = writeln!(
            s,
            "  door {} ({}) seen {} times from node(s) {}: own-node match {:.3} vs {:.3} in the {} other views there ({:+.3}, 95 % {:+.3} to {:+.3}), wrong {} vs {}{}",
            d.index, d.door, d.views, d.nodes.join(", "), d.match_door, d.match_other, d.other_views,
            d.difference, d.ci95[0], d.ci95[1], d.failures_door, d.failures_other,
            if d.found { ": changed" } else { "" }
        );
    }
    if let Some(z) = &a.zoom {
        zoom_text(&mut s, z);
    }
    if h.findings.is_empty() {
        let _ = writeln!(s, "\nFindings: none (the compass agrees with the reference heading within its resolution).");
    } else {
        let _ = writeln!(s, "\nFindings:");
        for f in &h.findings {
            let _ = writeln!(s, "  {}: {}\n    {}", f.effect, f.cause, f.evidence);
        }
    }
    for c in &h.confounded {
        let _ = writeln!(
            s,
            "  confounded ({}): {}; to separate them: {}",
            c.effects.join(", "),
            c.reason,
            c.separate_by
        );
    }
    for r in &h.recordings {
        for k in &r.skipped {
            let _ = writeln!(s, "  skipped ({}): {k}", r.trial_id);
        }
    }
    s
}

/// The zoom study in words (text report).
fn zoom_text(s: &mut String, z: &super::zoom::ZoomStudy) {
    let _ = writeln!(
        s,
        "\nDigital zoom against {} sweeps (IMA output along the view; peaks of the zoomed curves):",
        z.sweeps.len()
    );
    for w in &z.sweeps {
        let _ = writeln!(
            s,
            "  node {} facing {:.0}° (segment {}): scene {:.2} m ahead ({:.2}–{:.2} m across the view, D_eff {:.2} m); plain peak {:+.2} m ({:.2}), above ε_M over {:.2} m, with zoom {}",
            w.node, w.heading_deg, w.segment, w.depth_ahead_m, w.depth_min_m, w.depth_max_m,
            w.effective_depth_m, w.plain_peak_m, w.plain_peak_match, w.plain_width_m,
            w.zoom_width_m
                .iter()
                .zip(super::zoom::RHOS)
                .map(|(v, r)| format!("ρ {r}: {v:.2} m"))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for p in z.peaks.iter().filter(|p| p.segment == w.segment) {
            let _ =
                writeln!(
                s,
                "    ρ {} zoom {:<3}: peak {:+.2} m ({:.2}){}; eq. 3 {:+.2} m, extended {:+.2} m",
                p.rho_in,
                p.side,
                p.measured_m,
                p.peak_match,
                if p.at_sweep_end { " at the sweep's end" } else { "" },
                p.eq3_m,
                p.extended_m
            );
        }
    }
    let _ = writeln!(
        s,
        "  {} peaks inside their sweeps: eq. 3 misses them by {:.3} m RMS (zoom in {:+.3} m, zoom out {:+.3} m on average); the zoom on the new image's side by {:.3} m RMS (in {:+.3}, out {:+.3} m): {:.0} % less; with the depth mix of the footprints {:.3} m",
        z.peaks_used, z.rms_eq3_m, z.bias_eq3_in_m, z.bias_eq3_out_m, z.rms_extended_m,
        z.bias_extended_in_m, z.bias_extended_out_m, z.gain_pct, z.rms_extended_mixed_m
    );
    let p = &z.published;
    let _ = writeln!(
        s,
        "  the seed's case (ρ {}, D {} m): eq. 3 {:.2} m; extended zoom in {:.2} m, zoom out {:.2} m; the published ≤ {} m needs D ≤ {:.1} m (zoom out) or ≤ {:.1} m (zoom in)",
        p.rho_in, p.depth_m, p.eq3_m, p.extended_in_m, p.extended_out_m, p.published_max_m,
        p.depth_for_published_out_m, p.depth_for_published_in_m
    );
    let _ = writeln!(
        s,
        "  zoomed peaks over the plain peak: {}",
        z.amplitude_ratio
            .iter()
            .zip(super::zoom::RHOS)
            .map(|(v, r)| format!("ρ {r}: {v:.2}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
}

/// The zoom study in sentences and plots (report section).
fn zoom_section(
    z: &super::zoom::ZoomStudy,
    data: &TopologicalData,
    paragraphs: &mut Vec<String>,
    plots: &mut Vec<Plot>,
) {
    let p = &z.published;
    paragraphs.push(format!(
        "Digital zoom, {} sweeps through nodes: eq. 3 puts the zoomed curves' peaks D(1 − 1/ρ) from the node, but table 2 zooms the new image, not the node's: the zoom in matches D(ρ − 1) behind the node and the zoom out D(ρ − 1)/(2ρ − 1) in front. Over {} peaks eq. 3 misses by {:.2} m RMS (zoom-in peaks {:+.2} m, zoom-out {:+.2} m predicted minus measured distance), the corrected model by {:.2} m ({:.0} % less, nothing fitted). Weighting the depths across the view (footprints of environment.json) gives {:.2} m: the footprints omit what the camera sees above the desks, so the depth mix is not yet the better model.",
        z.sweeps.len(), z.peaks_used, z.rms_eq3_m, z.bias_eq3_in_m, z.bias_eq3_out_m,
        z.rms_extended_m, z.gain_pct, z.rms_extended_mixed_m
    ));
    paragraphs.push(format!(
        "The seed's own mismatch (ρ {}, D {} m): eq. 3 says {:.2} m, the corrected model {:.2} m for the zoom out and {:.2} m for the zoom in. The published \"not further than {} m\" is the zoom-out side at a scene of about {:.1} m or nearer — its \"the higher the zoom, the bigger the error\" is the factor ρ/(2ρ − 1) between the two models. The zoomed peaks reach {} of the plain peak (ρ {}), the resolution lost in the zoom.",
        p.rho_in, p.depth_m, p.eq3_m, p.extended_out_m, p.extended_in_m, p.published_max_m,
        p.depth_for_published_out_m,
        z.amplitude_ratio.iter().map(|v| format!("{:.0} %", v * 100.0)).collect::<Vec<_>>().join(", "),
        super::zoom::RHOS.map(|r| r.to_string()).join(", ")
    ));
    let used: Vec<&super::zoom::ZoomPeak> = z.peaks.iter().filter(|p| !p.at_sweep_end).collect();
    let lim = used
        .iter()
        .map(|p| {
            p.measured_m
                .abs()
                .max(p.eq3_m.abs())
                .max(p.extended_m.abs())
        })
        .fold(0.0_f64, f64::max);
    plots.push(Plot {
        id: "plot-topological-zoom-model".into(),
        title: "Zoomed-curve peaks: eq. 3 and the extended model against measurement".into(),
        x_label: "predicted peak (m from the node along the view)".into(),
        y_label: "measured peak (m)".into(),
        series: vec![
            Series::Line {
                name: "measured = predicted".into(),
                color: "#7f7f7f".into(),
                pts: vec![(-lim, -lim), (lim, lim)],
            },
            Series::Points {
                name: "eq. 3 (seed)".into(),
                color: "#d62728".into(),
                pts: used.iter().map(|p| (p.eq3_m, p.measured_m)).collect(),
            },
            Series::Points {
                name: "zoom on the new image (fieldcal)".into(),
                color: "#2ca02c".into(),
                pts: used.iter().map(|p| (p.extended_m, p.measured_m)).collect(),
            },
        ],
    });
    // Fig. 14/15 per sweep at ρ = 1.2, with both models' peak positions.
    let rho = super::zoom::RHOS[1];
    for w in &z.sweeps {
        let rows: Vec<&super::zoom::ZoomRow> = data
            .zoom
            .iter()
            .filter(|r| r.trial == w.trial && r.segment == w.segment && r.rho_in == rho)
            .collect();
        let line = |f: &dyn Fn(&super::zoom::ZoomRow) -> f64| -> Vec<(f64, f64)> {
            rows.iter().map(|r| (r.along_view_m, f(r))).collect()
        };
        let mut series = vec![
            Series::Line {
                name: "no zoom".into(),
                color: "#7f7f7f".into(),
                pts: line(&|r| r.match_plain),
            },
            Series::Line {
                name: format!("zoom in ρ {rho}"),
                color: "#2ca02c".into(),
                pts: line(&|r| r.match_zoom_in),
            },
            Series::Line {
                name: format!("zoom out ρ {:.3}", super::ima::rho_out(rho)),
                color: "#ff7f0e".into(),
                pts: line(&|r| r.match_zoom_out),
            },
        ];
        let marks = |f: &dyn Fn(&super::zoom::ZoomPeak) -> f64| -> Vec<(f64, f64)> {
            z.peaks
                .iter()
                .filter(|p| p.segment == w.segment && p.rho_in == rho)
                .flat_map(|p| [(f(p), 0.0), (f(p), 1.0), (f64::NAN, f64::NAN)])
                .filter(|q| q.0.is_finite())
                .collect()
        };
        series.push(Series::Points {
            name: "eq. 3 peaks".into(),
            color: "#d62728".into(),
            pts: marks(&|p| p.eq3_m),
        });
        series.push(Series::Points {
            name: "extended-model peaks".into(),
            color: "#1f77b4".into(),
            pts: marks(&|p| p.extended_m),
        });
        plots.push(Plot {
            id: format!("plot-topological-sweep-{}", w.segment),
            title: format!(
                "IMA output through node {} facing {:.0}° (scene {:.1} m ahead), ρ {rho}",
                w.node, w.heading_deg, w.depth_ahead_m
            ),
            x_label: "displacement towards the scene (m)".into(),
            y_label: "IMA output".into(),
            series,
        });
    }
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
                "Fig. 12: heading error turning in place ({} turns {})",
                sp.turns,
                if sp.counter_clockwise {
                    "counter-clockwise"
                } else {
                    "clockwise"
                }
            ),
            x_label: "true turn (deg)".into(),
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
    if let Some(g) = &a.gyro {
        let found: Vec<String> = g
            .params
            .iter()
            .filter(|p| p.found)
            .map(|p| {
                format!(
                    "{} {} {:+.3} (95 % {:+.3} to {:+.3})",
                    p.effect, p.key, p.value, p.ci95[0], p.ci95[1]
                )
            })
            .collect();
        paragraphs.push(format!(
            "The gyro against the visual compass ({} trusted readings in {} spins and runs through the node centres, no reference pose used): {}. Held out by run, the odometry-minus-compass heading error is {:.2}° RMS with a constant per run and {:.2}° with the effects found.",
            g.n,
            g.runs,
            if found.is_empty() {
                "no scale, bias or drift beyond the compass's resolution".to_string()
            } else {
                found.join("; ")
            },
            g.heldout_rms_before_deg,
            g.heldout_rms_after_deg
        ));
    }
    if let Some(z) = &a.zoom {
        zoom_section(z, data, &mut paragraphs, &mut plots);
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
        "odometry_heading_error_deg" => r.iter().map(|x| x.odometry_heading_error_deg).collect::<Vec<_>>(),
        "compass_deg" => r.iter().map(|x| x.compass_deg).collect::<Vec<_>>(),
        "odometry_turned_deg" => r.iter().map(|x| x.odometry_turned_deg).collect::<Vec<_>>(),
        "odometry_distance_m" => r.iter().map(|x| x.odometry_distance_m).collect::<Vec<_>>(),
        "run_time_s" => r.iter().map(|x| x.run_time_s).collect::<Vec<_>>(),
        "odometry_yaw_deg" => r.iter().map(|x| x.odometry_yaw_deg).collect::<Vec<_>>()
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
    let z = &data.zoom;
    let zoom = df!(
        "trial" => z.iter().map(|x| x.trial as u32).collect::<Vec<_>>(),
        "segment" => z.iter().map(|x| x.segment).collect::<Vec<_>>(),
        "node" => z.iter().map(|x| id(x.node)).collect::<Vec<_>>(),
        "along_view_m" => z.iter().map(|x| x.along_view_m).collect::<Vec<_>>(),
        "across_m" => z.iter().map(|x| x.across_m).collect::<Vec<_>>(),
        "rho_in" => z.iter().map(|x| x.rho_in).collect::<Vec<_>>(),
        "rho_out" => z.iter().map(|x| x.rho_out).collect::<Vec<_>>(),
        "match_plain" => z.iter().map(|x| x.match_plain).collect::<Vec<_>>(),
        "match_zoom_in" => z.iter().map(|x| x.match_zoom_in).collect::<Vec<_>>(),
        "match_zoom_out" => z.iter().map(|x| x.match_zoom_out).collect::<Vec<_>>()
    )
    .map_err(|e| crate::domain::table_error("zoom", e))?;
    Ok(vec![
        NamedTable {
            name: "topological_steps".into(),
            df: steps,
        },
        NamedTable {
            name: "topological_zoom".into(),
            df: zoom,
        },
        NamedTable {
            name: "topological_sweeps".into(),
            df: sweeps,
        },
    ])
}
