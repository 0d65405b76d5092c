//! `GET /report`: one HTML page, plots drawn as inline SVG on the server (no scripts or fonts
//! to fetch), readable in any browser. Each stored analysis brings its domain's
//! [`ReportSection`] (title, sentences, plot series, all computed by the domain); this module
//! only draws them, with the findings and the constants in force.

use std::fmt::Write;

pub use fieldcal_analysis::domain::{ReportSection, Series};

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn ticks(lo: f64, hi: f64) -> Vec<f64> {
    let span = (hi - lo).max(1e-12);
    let raw = span / 5.0;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(raw);
    let mut t = (lo / step).ceil() * step;
    let mut v = Vec::new();
    while t <= hi + 1e-9 * span {
        v.push(t);
        t += step;
    }
    v
}

/// An SVG plot with axes, ticks, a legend and a zero line.
pub fn plot(id: &str, title: &str, x_label: &str, y_label: &str, series: &[Series]) -> String {
    let (w, h, l, r, t, b) = (760.0, 340.0, 70.0, 20.0, 30.0, 50.0);
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    let mut see = |x: f64, y: f64| {
        if x.is_finite() && y.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    };
    for s in series {
        match s {
            Series::Line { pts, .. } | Series::Points { pts, .. } => {
                pts.iter().for_each(|&(x, y)| see(x, y))
            }
            Series::Band { pts, .. } => pts.iter().for_each(|&(x, lo, hi)| {
                see(x, lo);
                see(x, hi)
            }),
        }
    }
    if !x0.is_finite() {
        return format!("<p class=\"empty\">{}: no data</p>", esc(title));
    }
    y0 = y0.min(0.0);
    y1 = y1.max(0.0);
    let pad = (y1 - y0).max(1e-9) * 0.08;
    let (y0, y1) = (y0 - pad, y1 + pad);
    let (x0, x1) = if x1 > x0 {
        (x0, x1)
    } else {
        (x0 - 1.0, x1 + 1.0)
    };
    let has_points = series.iter().any(|s| matches!(s, Series::Points { .. }));
    let xpad = if has_points { (x1 - x0) * 0.05 } else { 0.0 };
    let (x0, x1) = (x0 - xpad, x1 + xpad);
    let px = |x: f64| l + (x - x0) / (x1 - x0) * (w - l - r);
    let py = |y: f64| t + (y1 - y) / (y1 - y0) * (h - t - b);
    let mut s = String::new();
    let _ = write!(s, "<figure><svg id=\"{id}\" class=\"plot\" xmlns=\"http://www.w3.org/2000/svg\" viewBox=\"0 0 {w} {h}\" width=\"{w}\" height=\"{h}\" role=\"img\" aria-label=\"{}\">", esc(title));
    let _ = write!(s, "<text x=\"{}\" y=\"18\" text-anchor=\"middle\" font-size=\"14\" font-weight=\"bold\">{}</text>", w / 2.0, esc(title));
    for tx in ticks(x0, x1) {
        let _ = write!(s, "<line x1=\"{0:.1}\" y1=\"{1:.1}\" x2=\"{0:.1}\" y2=\"{2:.1}\" stroke=\"#ddd\"/><text x=\"{0:.1}\" y=\"{3:.1}\" text-anchor=\"middle\" font-size=\"11\">{4}</text>", px(tx), t, h - b, h - b + 15.0, fmt_tick(tx));
    }
    for ty in ticks(y0, y1) {
        let _ = write!(s, "<line x1=\"{1:.1}\" y1=\"{0:.1}\" x2=\"{2:.1}\" y2=\"{0:.1}\" stroke=\"#ddd\"/><text x=\"{3:.1}\" y=\"{4:.1}\" text-anchor=\"end\" font-size=\"11\">{5}</text>", py(ty), l, w - r, l - 6.0, py(ty) + 4.0, fmt_tick(ty));
    }
    let _ = write!(s, "<line x1=\"{l}\" y1=\"{0:.1}\" x2=\"{1}\" y2=\"{0:.1}\" stroke=\"#444\" stroke-dasharray=\"4 3\"/>", py(0.0), w - r);
    let _ = write!(
        s,
        "<rect x=\"{l}\" y=\"{t}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#444\"/>",
        w - l - r,
        h - t - b
    );
    let _ = write!(
        s,
        "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\" font-size=\"12\">{}</text>",
        (l + w - r) / 2.0,
        h - 12.0,
        esc(x_label)
    );
    let _ = write!(s, "<text transform=\"translate(16 {}) rotate(-90)\" text-anchor=\"middle\" font-size=\"12\">{}</text>", (t + h - b) / 2.0, esc(y_label));
    for (i, se) in series.iter().enumerate() {
        let ly = t + 14.0 + 16.0 * i as f64;
        let (name, color) = match se {
            Series::Band { name, color, pts } => {
                let mut d = String::new();
                for (k, &(x, _, hi)) in pts.iter().enumerate() {
                    let _ = write!(
                        d,
                        "{}{:.1},{:.1} ",
                        if k == 0 { "M" } else { "L" },
                        px(x),
                        py(hi)
                    );
                }
                for &(x, lo, _) in pts.iter().rev() {
                    let _ = write!(d, "L{:.1},{:.1} ", px(x), py(lo));
                }
                let _ = write!(s, "<path class=\"band\" data-series=\"{}\" d=\"{d}Z\" fill=\"{}\" fill-opacity=\"0.25\" stroke=\"none\"/>", esc(name), esc(color));
                (name, esc(color))
            }
            Series::Line { name, color, pts } => {
                let p: Vec<String> = pts
                    .iter()
                    .filter(|(x, y)| x.is_finite() && y.is_finite())
                    .map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y)))
                    .collect();
                let _ = write!(s, "<polyline class=\"line\" data-series=\"{}\" data-points=\"{}\" points=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"1.5\"/>", esc(name), p.len(), p.join(" "), esc(color));
                (name, esc(color))
            }
            Series::Points { name, color, pts } => {
                let _ = write!(
                    s,
                    "<g class=\"points\" data-series=\"{}\" data-points=\"{}\">",
                    esc(name),
                    pts.len()
                );
                for &(x, y) in pts.iter().filter(|(x, y)| x.is_finite() && y.is_finite()) {
                    let _ = write!(s, "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3.5\" fill=\"{}\" fill-opacity=\"0.8\"/>", px(x), py(y), esc(color));
                }
                s.push_str("</g>");
                (name, esc(color))
            }
        };
        let _ = write!(s, "<rect x=\"{}\" y=\"{}\" width=\"12\" height=\"10\" fill=\"{color}\"/><text x=\"{}\" y=\"{}\" font-size=\"11\">{}</text>", w - r - 230.0, ly - 9.0, w - r - 214.0, ly, esc(name));
    }
    s.push_str("</svg></figure>");
    s
}

fn fmt_tick(v: f64) -> String {
    let v = if v.abs() < 1e-12 { 0.0 } else { v };
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_string()
}

/// One analysis's section: the domain's title, sentences and plots, then its text report.
pub fn domain_section(robot: &str, section: Option<&ReportSection>, text: Option<&str>) -> String {
    let mut s = String::new();
    match section {
        Some(sec) => {
            let _ = write!(
                s,
                "<section class=\"domain\"><h2>{} — {}</h2>",
                esc(&sec.title),
                esc(robot)
            );
            for p in &sec.paragraphs {
                let _ = write!(s, "<p>{}</p>", esc(p));
            }
            for p in &sec.plots {
                s.push_str(&plot(
                    &format!("{}-{}", p.id, slug(robot)),
                    &p.title,
                    &p.x_label,
                    &p.y_label,
                    &p.series,
                ));
            }
        }
        None => {
            let _ = write!(s, "<section class=\"domain\"><h2>{}</h2><p>This analysis was stored by an older engine without a report section; run a job to recompute it.</p>", esc(robot));
        }
    }
    s.push_str(&plain_words(text));
    s.push_str("</section>");
    s
}

fn slug(s: &str) -> String {
    s.chars()
        .map(|c| if c.is_ascii_alphanumeric() { c } else { '-' })
        .collect()
}

/// The analysis in plain words (the analysis's own report.txt), folded.
pub fn plain_words(text: Option<&str>) -> String {
    match text {
        Some(t) => format!(
            "<details><summary>The analysis in plain words</summary><pre>{}</pre></details>",
            esc(t)
        ),
        None => String::new(),
    }
}

/// The constants a robot fetches, with their intervals and provenance.
pub fn constants_table(robot: &str, constants: &[super::store::ConstantRow]) -> String {
    let mut s = format!("<section><h2>Constants in force — {}</h2><table class=\"constants\"><thead><tr><th>name</th><th>status</th><th>version</th><th>value</th><th>95 % interval</th><th>unit</th><th>valid from</th><th>from recordings</th><th>engine</th></tr></thead><tbody>", esc(robot));
    for c in constants {
        let recs: Vec<String> = c.provenance["recordings"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|r| r.as_str())
            .map(|r| r[..12.min(r.len())].to_string())
            .collect();
        let _ = write!(
            s,
            "<tr><td>{}</td><td class=\"status-{}\" title=\"{}\">{}</td><td>{}</td><td>{:.5}</td><td>[{:.5}, {:.5}]</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            esc(&c.name),
            esc(&c.status),
            esc(&c.evidence),
            if c.status == "finding" {
                "finding".to_string()
            } else {
                format!("<b>{}</b>: {}", esc(&c.status), esc(&c.evidence))
            },
            c.version,
            c.value,
            c.ci95[0],
            c.ci95[1],
            esc(&c.unit),
            esc(&c.valid_from),
            esc(&recs.join(", ")),
            esc(c.provenance["engine_version"].as_str().unwrap_or(""))
        );
    }
    s.push_str("</tbody></table></section>");
    s
}

pub fn findings_table(findings: &[serde_json::Value]) -> String {
    let mut s = String::from("<section><h2>Findings</h2><table id=\"findings\"><thead><tr><th>robot</th><th>kind</th><th>effect</th><th>parameters (95 % interval)</th><th>held-out gain</th><th>what it means</th></tr></thead><tbody>");
    for f in findings {
        let params: Vec<String> = f["parameters"]
            .as_object()
            .into_iter()
            .flatten()
            .map(|(k, v)| {
                let ci = &f["ci95"][k];
                format!(
                    "{k} = {:.4} [{:.4}, {:.4}]",
                    v.as_f64().unwrap_or(f64::NAN),
                    ci[0].as_f64().unwrap_or(f64::NAN),
                    ci[1].as_f64().unwrap_or(f64::NAN)
                )
            })
            .collect();
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td><b>{}</b></td><td>{}</td><td>{:.1} %</td><td>{}</td></tr>",
            esc(f["robot"].as_str().unwrap_or("")),
            esc(f["kind"].as_str().unwrap_or("")),
            esc(f["effect"].as_str().unwrap_or("")),
            esc(&params.join("; ")),
            f["gain_pct"].as_f64().unwrap_or(f64::NAN),
            esc(f["cause"].as_str().unwrap_or(""))
        );
    }
    if findings.is_empty() {
        s.push_str(
            "<tr><td colspan=\"6\">No findings yet: upload recordings and run a job.</td></tr>",
        );
    }
    s.push_str("</tbody></table></section>");
    s
}

pub fn page(sections: &[String], engine: &str, generated_at: &str) -> String {
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>fieldcal report</title><style>\
body{{font-family:sans-serif;max-width:1000px;margin:2em auto;color:#222}}table{{border-collapse:collapse;width:100%;font-size:13px}}\
td,th{{border:1px solid #ccc;padding:4px;vertical-align:top}}th{{background:#f2f2f2}}figure{{margin:1em 0}}</style></head><body>\
<h1>fieldcal report</h1><p>Engine {engine}; generated {generated_at}. Every number comes from the stored analyses (<a href=\"/v1/findings\">findings</a>, <a href=\"/v1/tables\">tables</a>).</p>{}\
<script>for(const s of document.querySelectorAll('svg.plot')){{const b=s.getBoundingClientRect();s.dataset.renderedWidth=Math.round(b.width);s.dataset.renderedHeight=Math.round(b.height);s.dataset.marks=s.querySelectorAll('polyline,circle,path.band').length;}}document.body.dataset.plotsRendered=document.querySelectorAll('svg.plot').length;</script></body></html>",
        sections.join("\n")
    )
}

/// One constant's history: every re-estimate with its interval, and the version in force,
/// against hours since its first estimate. `drift` rows are the store's (`at`, `new_value`,
/// `new_ci95`, `new_version`).
pub fn constant_history(
    robot: &str,
    c: &super::store::ConstantRow,
    drift: &[serde_json::Value],
) -> String {
    let t = |v: &serde_json::Value| {
        v["at"]
            .as_str()
            .and_then(|a| humantime::parse_rfc3339_weak(a).ok())
    };
    let t0 = drift.iter().filter_map(t).min();
    let hours = |v: &serde_json::Value| match (t(v), t0) {
        (Some(a), Some(b)) => a.duration_since(b).unwrap_or_default().as_secs_f64() / 3600.0,
        _ => f64::NAN,
    };
    let mut band = Vec::new();
    let mut est = Vec::new();
    let mut in_force = Vec::new();
    let mut current = f64::NAN;
    for d in drift {
        let x = hours(d);
        let v = d["new_value"].as_f64().unwrap_or(f64::NAN);
        let ci = |i: usize| d["new_ci95"][i].as_f64().unwrap_or(f64::NAN);
        band.push((x, ci(0), ci(1)));
        est.push((x, v));
        if d["new_version"].as_i64().is_some() {
            current = v;
        } else if current.is_nan() {
            current = d["previous_value"].as_f64().unwrap_or(v);
        }
        in_force.push((x, current));
    }
    let unit = if c.unit.is_empty() {
        String::new()
    } else {
        format!(" ({})", c.unit)
    };
    let id = format!("plot-constant-{}-{}", slug(&c.name), slug(robot));
    let title = format!(
        "{} — version {} in force; {} re-estimate(s)",
        c.name,
        c.version,
        drift.len()
    );
    plot(
        &id,
        &title,
        "hours since the first estimate",
        &format!("value{unit}"),
        &[
            Series::Band {
                name: "95 % interval of each estimate".into(),
                color: "#9ecae1".into(),
                pts: band,
            },
            Series::Points {
                name: "re-estimates".into(),
                color: "#3182bd".into(),
                pts: est,
            },
            Series::Line {
                name: "version in force".into(),
                color: "#e6550d".into(),
                pts: in_force,
            },
        ],
    )
}

/// Every constant of a robot over time (one plot each).
pub fn history_section(
    robot: &str,
    constants: &[super::store::ConstantRow],
    drifts: &[Vec<serde_json::Value>],
) -> String {
    let mut s = format!(
        "<section class=\"history\"><h2>Constants over time — {}</h2>",
        esc(robot)
    );
    for (c, d) in constants.iter().zip(drifts) {
        s.push_str(&constant_history(robot, c, d));
    }
    s.push_str("</section>");
    s
}
