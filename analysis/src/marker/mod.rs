//! The two-sphere trailer marker (seed 002, Capra): `marker_sphere` recordings through both
//! pipelines (the seed's HoughCircles + HSV + eqs. 4.5–4.9, and the improved one: colour
//! blobs, sub-pixel outline, exact sphere back-projection), the tidy detection and pose
//! tables, the seed-style tables per distance and angle with Wilson intervals, the working
//! range, and the engine over the detections (camera effects, `camera.*` constants).
//!
//! `extract` (recordings → poses and compressed images), `detect` (OpenCV edge, feature
//! `vision`), `outline` (sub-pixel edge points), `geometry` (cone fit, seed formulas, wrap),
//! `camera` (plumb_bob), `model` (the engine's problem), `domain` (registry entry).

pub mod camera;
#[cfg(feature = "vision")]
pub mod detect;
mod domain;
pub mod extract;
pub mod geometry;
#[cfg(feature = "vision")]
pub mod model;
pub mod outline;
pub mod tables;
#[cfg(all(test, feature = "vision"))]
mod tests;

pub use domain::{MarkerDomain, KIND, TABLE_KIND};

#[cfg(feature = "vision")]
pub use analysis::*;

#[cfg(feature = "vision")]
mod analysis {
    use std::collections::BTreeMap;

    use fieldcal_ingest::recording::Recording;
    use polars::prelude::*;
    use serde::Serialize;

    use super::detect::{detect_recording, ImageResult, Settings};
    use super::extract::{load_index, MarkerTrial};
    use super::geometry::{wilson95, wrap_deg};
    use super::model::MarkerProblem;
    use crate::discovery::{self, Criteria, Problem};
    use crate::domain::NamedTable;
    use crate::report::{AnalysisHeader, RecordingUsed};
    use crate::{AnalysisError, Result};

    /// One bin of the seed-style tables (per distance, per camera angle, per marker yaw).
    #[derive(Debug, Clone, Serialize)]
    pub struct BinRow {
        pub pipeline: &'static str,
        pub by: &'static str,
        pub value: f64,
        pub images: usize,
        pub both_found: usize,
        pub detection_rate: f64,
        pub detection_ci95: [f64; 2],
        pub distance_error_mean_mm: f64,
        pub distance_error_sd_mm: f64,
        pub yaw_error_mean_deg: f64,
        pub yaw_error_sd_deg: f64,
        /// Seed: its ψ (the true roll is 0); improved: elevation error.
        pub tilt_error_mean_deg: f64,
        pub tilt_error_sd_deg: f64,
    }

    /// The largest distance with both spheres found in ≥ 90 % of images, and whether the
    /// distance error stays within the seed's ±10 mm requirement up to it.
    #[derive(Debug, Clone, Serialize)]
    pub struct WorkingRange {
        pub pipeline: &'static str,
        pub working_range_mm: Option<f64>,
        /// Largest |mean distance error| over the bins up to the working range (mm).
        pub worst_mean_distance_error_mm: f64,
        pub meets_requirement: bool,
    }

    /// The improved pipeline before and after compensation with the engine's findings, each
    /// pose compensated by the model fitted without its fold (grouped K-fold over poses).
    #[derive(Debug, Clone, Serialize)]
    pub struct Compensation {
        pub effects: Vec<String>,
        pub validation: String,
        pub images: usize,
        pub distance_rms_mm: [f64; 2],
        pub yaw_rms_deg: [f64; 2],
        pub elevation_rms_deg: [f64; 2],
        /// Per distance bin: (distance mm, mean distance error before, after).
        pub by_distance_mm: Vec<(f64, f64, f64)>,
    }

    /// The whole analysis (`analyze --json`).
    #[derive(Debug, Clone, Serialize)]
    pub struct MarkerAnalysis {
        #[serde(flatten)]
        pub header: AnalysisHeader,
        pub images: usize,
        pub images_skipped: usize,
        /// Why images were skipped, with counts.
        pub skips: BTreeMap<String, usize>,
        pub bins: Vec<BinRow>,
        pub working_range: Vec<WorkingRange>,
        pub requirement_mm: f64,
        pub requirement_range_mm: f64,
        /// `None` when the engine found nothing to compensate.
        pub compensation: Option<Compensation>,
    }

    /// The trials and every image's result.
    pub struct MarkerData {
        pub trials: Vec<MarkerTrial>,
        /// (trial, global pose index, result)
        pub results: Vec<(usize, usize, ImageResult)>,
        pub n_poses: usize,
    }

    /// Index each recording and run both pipelines over its images as they are read (memory
    /// flat in the number of images).
    pub fn detect(paths: &[Recording], s: &Settings) -> Result<MarkerData> {
        let trials: Vec<MarkerTrial> = paths.iter().map(load_index).collect::<Result<_>>()?;
        let mut results = Vec::new();
        let mut offset = 0;
        for (t, (trial, rec)) in trials.iter().zip(paths).enumerate() {
            for r in detect_recording(rec, trial, s)? {
                results.push((t, offset + r.pose, r));
            }
            offset += trial.poses.len();
        }
        Ok(MarkerData {
            trials,
            results,
            n_poses: offset,
        })
    }

    /// The engine's problem of the detections; `None` without any camera_info.
    pub fn problem(data: &MarkerData) -> Option<MarkerProblem> {
        let camera = data
            .trials
            .iter()
            .flat_map(|t| t.images.iter())
            .find_map(|i| i.camera)?;
        let rows: Vec<(usize, &ImageResult)> = data
            .results
            .iter()
            .filter(|(_, _, r)| r.skip.is_none())
            .map(|(_, p, r)| (*p, r))
            .collect();
        Some(MarkerProblem::new(camera, &rows, data.n_poses))
    }

    /// The engine's search alone (power studies).
    pub fn discover_only(paths: &[Recording], criteria: &Criteria) -> Result<discovery::Discovery> {
        let data = detect(paths, &Settings::default())?;
        let p = problem(&data).ok_or_else(|| AnalysisError::Data {
            origin: super::KIND.into(),
            reason: "no image has a camera_info".into(),
        })?;
        Ok(discovery::discover(&p, criteria))
    }

    fn mean_sd(v: &[f64]) -> (f64, f64) {
        if v.is_empty() {
            return (f64::NAN, f64::NAN);
        }
        let n = v.len() as f64;
        let m = v.iter().sum::<f64>() / n;
        let sd = if v.len() > 1 {
            (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        (m, sd)
    }

    /// Errors of one image, per pipeline: (distance mm, yaw deg, tilt deg), measured − true.
    pub fn errors(r: &ImageResult) -> [Option<[f64; 3]>; 2] {
        let t = &r.truth;
        [
            r.seed.map(|s| {
                [
                    (s.distance_m - t.distance_m) * 1e3,
                    wrap_deg(s.rot_y_deg - t.yaw_deg),
                    s.rot_z_deg,
                ]
            }),
            r.improved.map(|m| {
                [
                    (m.distance_m - t.distance_m) * 1e3,
                    wrap_deg(m.yaw_deg - t.yaw_deg),
                    m.elevation_deg - t.elevation_deg,
                ]
            }),
        ]
    }

    pub const PIPELINES: [&str; 2] = ["seed", "improved"];

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
    }

    /// Held-out compensation of the improved pipeline with the chosen effects.
    fn compensation(
        data: &MarkerData,
        p: &MarkerProblem,
        d: &discovery::Discovery,
        folds: usize,
    ) -> Option<Compensation> {
        if d.chosen.is_empty() || p.n_groups() < 2 {
            return None;
        }
        let (fold_of, params) = discovery::fold_fits(p, &d.chosen, folds);
        let k = params.len();
        let fx_of_fold: Vec<_> = params.iter().map(|q| p.effects_of(&d.chosen, q)).collect();
        let (mut before, mut after): (Vec<[f64; 3]>, Vec<[f64; 3]>) = (Vec::new(), Vec::new());
        let mut dist_bins: BTreeMap<i64, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
        for (t, pose, r) in &data.results {
            let (Some(m), Some(fo), Some(fb)) = (r.improved, r.spheres[0].fit, r.spheres[1].fit)
            else {
                continue;
            };
            let g = p.group_of_pose[*pose];
            if g == u32::MAX {
                continue;
            }
            let fx = &fx_of_fold[fold_of[g as usize]];
            let (Some(o), Some(b)) = (
                super::model::compensate(&p.camera, fx, &fo, r.spheres[0].radius_m),
                super::model::compensate(&p.camera, fx, &fb, r.spheres[1].radius_m),
            ) else {
                continue;
            };
            let c = super::geometry::MarkerPose::from_centres(&o, &b);
            let e = |q: &super::geometry::MarkerPose| {
                [
                    (q.distance_m - r.truth.distance_m) * 1e3,
                    wrap_deg(q.yaw_deg - r.truth.yaw_deg),
                    q.elevation_deg - r.truth.elevation_deg,
                ]
            };
            let (e0, e1) = (e(&m), e(&c));
            let key = data.trials[*t].poses[r.pose]
                .distance_mm
                .unwrap_or((r.truth.distance_m * 100.0).round() * 10.0);
            let bin = dist_bins.entry(key.round() as i64).or_default();
            bin.0.push(e0[0]);
            bin.1.push(e1[0]);
            before.push(e0);
            after.push(e1);
        }
        if before.is_empty() {
            return None;
        }
        let col = |v: &[[f64; 3]], i: usize| rms(&v.iter().map(|e| e[i]).collect::<Vec<_>>());
        let names = d
            .chosen
            .iter()
            .map(|&e| p.candidates()[e].name.clone())
            .collect();
        Some(Compensation {
            effects: names,
            validation: format!(
                "{k}-fold over poses: each pose compensated by the model fitted without its fold"
            ),
            images: before.len(),
            distance_rms_mm: [col(&before, 0), col(&after, 0)],
            yaw_rms_deg: [col(&before, 1), col(&after, 1)],
            elevation_rms_deg: [col(&before, 2), col(&after, 2)],
            by_distance_mm: dist_bins
                .into_iter()
                .map(|(k, (b, a))| (k as f64, mean_sd(&b).0, mean_sd(&a).0))
                .collect(),
        })
    }

    fn bins(data: &MarkerData) -> Vec<BinRow> {
        type Key = fn(&MarkerData, usize, &ImageResult) -> f64;
        let by: [(&'static str, Key); 4] = [
            ("distance_mm", |d, t, r| {
                d.trials[t].poses[r.pose]
                    .distance_mm
                    .unwrap_or((r.truth.distance_m * 100.0).round() * 10.0)
            }),
            ("camera_angle_deg", |d, t, r| {
                d.trials[t].poses[r.pose]
                    .camera_angle_deg
                    .unwrap_or(f64::NAN)
            }),
            ("marker_yaw_deg", |d, t, r| {
                d.trials[t].poses[r.pose]
                    .marker_yaw_deg
                    .unwrap_or(r.truth.yaw_deg.round())
            }),
            // The illumination level of the seed's lighting test (detection rate is what a
            // lighting change moves, not geometry).
            ("lighting", |d, t, r| {
                d.trials[t].poses[r.pose].lighting.unwrap_or(f64::NAN)
            }),
        ];
        let mut out = Vec::new();
        for (name, key) in by {
            let mut groups: BTreeMap<i64, Vec<&ImageResult>> = BTreeMap::new();
            for (t, _, r) in &data.results {
                if r.skip.is_some() {
                    continue;
                }
                let k = key(data, *t, r);
                if k.is_finite() {
                    groups
                        .entry((k * 1000.0).round() as i64)
                        .or_default()
                        .push(r);
                }
            }
            if groups.len() < 2 && name != "distance_mm" {
                continue;
            }
            for (k, rs) in &groups {
                for (p, pipeline) in PIPELINES.iter().enumerate() {
                    let errs: Vec<[f64; 3]> = rs.iter().filter_map(|r| errors(r)[p]).collect();
                    let (rate, lo, hi) = wilson95(errs.len(), rs.len());
                    let col = |i: usize| mean_sd(&errs.iter().map(|e| e[i]).collect::<Vec<_>>());
                    let (dm, ds) = col(0);
                    let (ym, ys) = col(1);
                    let (tm, ts) = col(2);
                    out.push(BinRow {
                        pipeline,
                        by: name,
                        value: *k as f64 / 1000.0,
                        images: rs.len(),
                        both_found: errs.len(),
                        detection_rate: rate,
                        detection_ci95: [lo, hi],
                        distance_error_mean_mm: dm,
                        distance_error_sd_mm: ds,
                        yaw_error_mean_deg: ym,
                        yaw_error_sd_deg: ys,
                        tilt_error_mean_deg: tm,
                        tilt_error_sd_deg: ts,
                    });
                }
            }
        }
        out
    }

    fn working_range(bins: &[BinRow], requirement_mm: f64) -> Vec<WorkingRange> {
        PIPELINES
            .iter()
            .map(|p| {
                let d: Vec<&BinRow> = bins
                    .iter()
                    .filter(|b| b.pipeline == *p && b.by == "distance_mm")
                    .collect();
                let range = d
                    .iter()
                    .filter(|b| b.detection_rate >= 0.9)
                    .map(|b| b.value)
                    .fold(None, |a: Option<f64>, v| Some(a.map_or(v, |a| a.max(v))));
                let worst = d
                    .iter()
                    .filter(|b| range.is_some_and(|r| b.value <= r) && b.both_found > 0)
                    .map(|b| b.distance_error_mean_mm.abs())
                    .fold(0.0, f64::max);
                WorkingRange {
                    pipeline: p,
                    working_range_mm: range,
                    worst_mean_distance_error_mm: worst,
                    meets_requirement: range.is_some() && worst <= requirement_mm,
                }
            })
            .collect()
    }

    /// Analyse `marker_sphere` recordings together.
    pub fn analyze(
        paths: &[Recording],
        criteria: &Criteria,
    ) -> Result<(MarkerAnalysis, MarkerData)> {
        let data = detect(paths, &Settings::default())?;
        let p = problem(&data).ok_or_else(|| AnalysisError::Data {
            origin: paths
                .first()
                .map(|p| p.path.display().to_string())
                .unwrap_or_default(),
            reason: "no image has a camera_info (topic /camera/camera_info)".into(),
        })?;
        let d = discovery::discover(&p, criteria);
        let recordings = data
            .trials
            .iter()
            .map(|t| RecordingUsed {
                path: t.source.clone(),
                trial_id: t.trial_id.clone(),
                segments: t.poses.len(),
                messages: t.messages.clone(),
                scans: 0,
                skipped: t.skipped.clone(),
            })
            .collect();
        let robot = data
            .trials
            .first()
            .map(|t| t.robot.clone())
            .unwrap_or_default();
        let mut header = AnalysisHeader::new(
            super::KIND,
            robot,
            recordings,
            "the nominal camera_info (pinhole + plumb_bob) and a perfect outline detector",
            &d,
            crate::sim::effects::cause,
            "poses",
        );
        header.baseline.unit = "px".into();
        let mut skips: BTreeMap<String, usize> = BTreeMap::new();
        for (_, _, r) in &data.results {
            if let Some(s) = &r.skip {
                *skips.entry(s.clone()).or_default() += 1;
            }
        }
        let bins = bins(&data);
        let compensation = compensation(&data, &p, &d, criteria.folds);
        let requirement_mm = 10.0;
        let a = MarkerAnalysis {
            header,
            images: data.results.len(),
            images_skipped: skips.values().sum(),
            skips,
            working_range: working_range(&bins, requirement_mm),
            bins,
            requirement_mm,
            requirement_range_mm: 1000.0,
            compensation,
        };
        Ok((a, data))
    }

    /// The detection table (one row per sphere per image), the pose table (one row per image,
    /// both pipelines) and the bins.
    pub fn named_tables(a: &MarkerAnalysis, data: &MarkerData) -> Result<Vec<NamedTable>> {
        let rs = &data.results;
        let mut det: BTreeMap<&str, Vec<f64>> = BTreeMap::new();
        let (mut trial, mut segment, mut image, mut colour, mut flag) =
            (vec![], vec![], vec![], vec![], vec![]);
        for (t, _, r) in rs {
            for s in &r.spheres {
                trial.push(data.trials[*t].trial_id.clone());
                segment.push(data.trials[*t].poses[r.pose].segment);
                image.push(r.image as u32);
                colour.push(s.colour.name());
                flag.push(r.skip.clone().unwrap_or_else(|| s.flag.to_string()));
                let ea = s.expected_axis_px.map_or([f64::NAN; 2], |v| [v.x, v.y]);
                let da = s.detected_axis_px.map_or([f64::NAN; 2], |v| [v.x, v.y]);
                let c = s.fit.map_or([f64::NAN; 3], |f| {
                    let c = f.centre_in_camera_m;
                    [c.x, c.y, c.z]
                });
                for (k, v) in [
                    ("expected_u_px", ea[0]),
                    ("expected_v_px", ea[1]),
                    ("expected_radius_px", s.expected_radius_px),
                    ("detected_u_px", da[0]),
                    ("detected_v_px", da[1]),
                    ("detected_radius_px", s.detected_radius_px),
                    ("centre_x_m", c[0]),
                    ("centre_y_m", c[1]),
                    ("centre_z_m", c[2]),
                    ("outline_points", s.outline_points as f64),
                ] {
                    det.entry(k).or_default().push(v);
                }
            }
        }
        let mut cols = vec![
            Column::new("trial".into(), trial),
            Column::new("segment".into(), segment),
            Column::new("image".into(), image),
            Column::new("sphere".into(), colour),
            Column::new("flag".into(), flag),
        ];
        for (k, v) in det {
            cols.push(Column::new(k.into(), v));
        }
        let detections = DataFrame::new_infer_height(cols)
            .map_err(|e| crate::domain::table_error("detections", e))?;
        let mut pose_cols: BTreeMap<String, Vec<f64>> = BTreeMap::new();
        let (mut ptrial, mut pseg, mut pimg) = (vec![], vec![], vec![]);
        for (t, _, r) in rs {
            ptrial.push(data.trials[*t].trial_id.clone());
            pseg.push(data.trials[*t].poses[r.pose].segment);
            pimg.push(r.image as u32);
            let e = errors(r);
            let mut put = |k: &str, v: f64| pose_cols.entry(k.to_string()).or_default().push(v);
            put("true_distance_mm", r.truth.distance_m * 1e3);
            put("true_yaw_deg", r.truth.yaw_deg);
            put("true_elevation_deg", r.truth.elevation_deg);
            put(
                "seed_distance_mm",
                r.seed.map_or(f64::NAN, |s| s.distance_m * 1e3),
            );
            put("seed_rot_y_deg", r.seed.map_or(f64::NAN, |s| s.rot_y_deg));
            put("seed_rot_z_deg", r.seed.map_or(f64::NAN, |s| s.rot_z_deg));
            put(
                "improved_distance_mm",
                r.improved.map_or(f64::NAN, |m| m.distance_m * 1e3),
            );
            put(
                "improved_yaw_deg",
                r.improved.map_or(f64::NAN, |m| m.yaw_deg),
            );
            put(
                "improved_elevation_deg",
                r.improved.map_or(f64::NAN, |m| m.elevation_deg),
            );
            put(
                "improved_distance_sd_mm",
                r.improved_cov_m2
                    .map_or(f64::NAN, |c| c.trace().sqrt() * 1e3),
            );
            for (p, name) in PIPELINES.iter().enumerate() {
                let v = e[p].unwrap_or([f64::NAN; 3]);
                put(&format!("{name}_distance_error_mm"), v[0]);
                put(&format!("{name}_yaw_error_deg"), v[1]);
                put(&format!("{name}_tilt_error_deg"), v[2]);
            }
        }
        let mut cols = vec![
            Column::new("trial".into(), ptrial),
            Column::new("segment".into(), pseg),
            Column::new("image".into(), pimg),
        ];
        for (k, v) in pose_cols {
            cols.push(Column::new(k.into(), v));
        }
        let poses = DataFrame::new_infer_height(cols)
            .map_err(|e| crate::domain::table_error("poses", e))?;
        let b = &a.bins;
        let bins = df!(
            "pipeline" => b.iter().map(|x| x.pipeline).collect::<Vec<_>>(),
            "by" => b.iter().map(|x| x.by).collect::<Vec<_>>(),
            "value" => b.iter().map(|x| x.value).collect::<Vec<_>>(),
            "images" => b.iter().map(|x| x.images as u32).collect::<Vec<_>>(),
            "both_found" => b.iter().map(|x| x.both_found as u32).collect::<Vec<_>>(),
            "detection_rate" => b.iter().map(|x| x.detection_rate).collect::<Vec<_>>(),
            "detection_ci95_low" => b.iter().map(|x| x.detection_ci95[0]).collect::<Vec<_>>(),
            "detection_ci95_high" => b.iter().map(|x| x.detection_ci95[1]).collect::<Vec<_>>(),
            "distance_error_mean_mm" => b.iter().map(|x| x.distance_error_mean_mm).collect::<Vec<_>>(),
            "distance_error_sd_mm" => b.iter().map(|x| x.distance_error_sd_mm).collect::<Vec<_>>(),
            "yaw_error_mean_deg" => b.iter().map(|x| x.yaw_error_mean_deg).collect::<Vec<_>>(),
            "yaw_error_sd_deg" => b.iter().map(|x| x.yaw_error_sd_deg).collect::<Vec<_>>(),
            "tilt_error_mean_deg" => b.iter().map(|x| x.tilt_error_mean_deg).collect::<Vec<_>>(),
            "tilt_error_sd_deg" => b.iter().map(|x| x.tilt_error_sd_deg).collect::<Vec<_>>()
        )
        .map_err(|e| crate::domain::table_error("bins", e))?;
        Ok(vec![
            NamedTable {
                name: "detections".into(),
                df: detections,
            },
            NamedTable {
                name: "poses".into(),
                df: poses,
            },
            NamedTable {
                name: "bins".into(),
                df: bins,
            },
        ])
    }
}
