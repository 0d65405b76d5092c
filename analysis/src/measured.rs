//! Published measurement tables (`datasets/measured/*.csv`): reading them with clear errors
//! and telling which analysis a table belongs to from its columns.

use std::path::Path;

use polars::prelude::*;

use crate::{AnalysisError, Result};

/// Which published table a CSV file is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TableKind {
    /// DTU chapter 4: straight runs (direction, commanded_m, compensation_pct, …).
    OdometryStraight,
    /// DTU tables 5.1 / 5.2: one estimator drove (est_x_m, est_y_m, est_theta_deg).
    InitialPoseSingle,
    /// DTU table 5.3: both estimators, the robot drove on their mean.
    InitialPoseCombined,
    /// Capra table 5.1: real vs measured distance of the two-sphere marker.
    MarkerDistance,
    /// Capra tables 5.2–5.12: true Y rotation and distance vs the seed's measured Y and Z.
    MarkerOrientation,
}

/// A table read into memory.
pub struct Table {
    pub origin: String,
    pub df: DataFrame,
}

impl Table {
    /// Read a table to analyse: one without rows is an error.
    pub fn read(path: &Path) -> Result<Table> {
        let t = Table::read_any(path)?;
        if t.df.height() == 0 {
            return Err(AnalysisError::Data {
                origin: t.origin,
                reason: "the table has no rows".into(),
            });
        }
        Ok(t)
    }

    /// Read a table to serve: a header without rows is an empty table.
    pub fn read_any(path: &Path) -> Result<Table> {
        let origin = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| AnalysisError::Data {
            origin: origin.clone(),
            reason: format!("cannot read: {e}"),
        })?;
        Table::from_csv_bytes(&origin, &bytes)
    }

    /// Read a table an analysis wrote (`domain::write_tables`): from its CSV copy when there
    /// is one, else from its Parquet file (large tables have no CSV copy by default).
    pub fn read_written(parquet: &Path) -> Result<Table> {
        let csv = parquet.with_extension("csv");
        if csv.exists() {
            return Table::read_any(&csv);
        }
        let origin = parquet.display().to_string();
        let bad = |reason: String| AnalysisError::Data {
            origin: origin.clone(),
            reason,
        };
        let file = std::fs::File::open(parquet).map_err(|e| bad(format!("cannot read: {e}")))?;
        let df = ParquetReader::new(file)
            .finish()
            .map_err(|e| bad(format!("not a readable Parquet table: {e}")))?;
        Ok(Table { origin, df })
    }

    /// The table as CSV (header and rows), as `write_tables` writes it.
    pub fn to_csv_bytes(&mut self) -> Result<Vec<u8>> {
        let mut out = Vec::new();
        CsvWriter::new(&mut out)
            .finish(&mut self.df)
            .map_err(|e| AnalysisError::Data {
                origin: self.origin.clone(),
                reason: format!("cannot write as CSV: {e}"),
            })?;
        Ok(out)
    }

    /// Parse CSV bytes (the one CSV path: files, uploads and the fuzz target); `origin` names
    /// the table in errors.
    pub fn from_csv_bytes(origin: &str, bytes: &[u8]) -> Result<Table> {
        let bad = |e: PolarsError| AnalysisError::Data {
            origin: origin.to_string(),
            reason: format!("not a readable CSV table: {e}"),
        };
        let df = CsvReadOptions::default()
            .with_has_header(true)
            .into_reader_with_file_handle(std::io::Cursor::new(bytes))
            .finish()
            .map_err(bad)?;
        Ok(Table {
            origin: origin.to_string(),
            df,
        })
    }

    pub fn has(&self, col: &str) -> bool {
        self.df.get_column_names().iter().any(|c| c.as_str() == col)
    }

    pub fn kind(&self) -> Option<TableKind> {
        if [
            "direction",
            "commanded_m",
            "compensation_pct",
            "mean_offset_x_cm",
        ]
        .iter()
        .all(|c| self.has(c))
        {
            Some(TableKind::OdometryStraight)
        } else if ["final_offset_y_cm", "laser_theta_deg", "vision_theta_deg"]
            .iter()
            .all(|c| self.has(c))
        {
            Some(TableKind::InitialPoseCombined)
        } else if ["final_offset_y_cm", "est_theta_deg"]
            .iter()
            .all(|c| self.has(c))
        {
            Some(TableKind::InitialPoseSingle)
        } else if ["real_distance_mm", "measured_distance_mm"]
            .iter()
            .all(|c| self.has(c))
        {
            Some(TableKind::MarkerDistance)
        } else if [
            "true_rot_y_deg",
            "distance_mm",
            "measured_rot_y_deg",
            "measured_rot_z_deg",
        ]
        .iter()
        .all(|c| self.has(c))
        {
            Some(TableKind::MarkerOrientation)
        } else {
            None
        }
    }

    fn column(&self, name: &str) -> Result<&Column> {
        self.df.column(name).map_err(|_| AnalysisError::Data {
            origin: self.origin.clone(),
            reason: format!("no column `{name}`"),
        })
    }

    /// A numeric column; empty cells are `None`, anything else that is not a finite number
    /// is an error naming the column and row.
    pub fn f64s(&self, name: &str) -> Result<Vec<Option<f64>>> {
        let c = self.column(name)?;
        let s = c.cast(&DataType::String).map_err(|e| AnalysisError::Data {
            origin: self.origin.clone(),
            reason: format!("column `{name}`: {e}"),
        })?;
        let s = s.str().map_err(|e| AnalysisError::Data {
            origin: self.origin.clone(),
            reason: format!("column `{name}`: {e}"),
        })?;
        (0..s.len())
            .map(|i| s.get(i))
            .enumerate()
            .map(|(i, v)| match v.map(str::trim) {
                None | Some("") => Ok(None),
                Some(t) => match t.trim_start_matches('+').parse::<f64>() {
                    Ok(x) if x.is_finite() => Ok(Some(x)),
                    _ => Err(AnalysisError::Data {
                        origin: self.origin.clone(),
                        reason: format!(
                            "column `{name}`, data row {}: `{t}` is not a finite number",
                            i + 1
                        ),
                    }),
                },
            })
            .collect()
    }

    /// A numeric column that must be filled in every row.
    pub fn f64s_required(&self, name: &str) -> Result<Vec<f64>> {
        self.f64s(name)?
            .into_iter()
            .enumerate()
            .map(|(i, v)| {
                v.ok_or_else(|| AnalysisError::Data {
                    origin: self.origin.clone(),
                    reason: format!("column `{name}`, data row {}: empty", i + 1),
                })
            })
            .collect()
    }

    pub fn strs(&self, name: &str) -> Result<Vec<String>> {
        let c = self.column(name)?;
        let s = c.cast(&DataType::String).map_err(|e| AnalysisError::Data {
            origin: self.origin.clone(),
            reason: format!("column `{name}`: {e}"),
        })?;
        let s = s.str().map_err(|e| AnalysisError::Data {
            origin: self.origin.clone(),
            reason: format!("column `{name}`: {e}"),
        })?;
        Ok((0..s.len())
            .map(|i| s.get(i).unwrap_or("").to_string())
            .collect())
    }
}

impl Table {
    /// Rows as JSON objects: numeric columns as numbers (empty cells null), the rest as text.
    pub fn to_json_rows(&self) -> Vec<serde_json::Map<String, serde_json::Value>> {
        let names: Vec<String> = self
            .df
            .get_column_names()
            .iter()
            .map(|c| c.to_string())
            .collect();
        let cols: Vec<Vec<serde_json::Value>> = names
            .iter()
            .map(|n| {
                let col = self.df.column(n).expect("listed column");
                let as_f64 = if col.dtype().is_primitive_numeric() {
                    col.cast(&DataType::Float64).ok()
                } else {
                    None
                };
                match as_f64.as_ref().and_then(|c| c.f64().ok()) {
                    // NaN and missing both become null (JSON has no NaN).
                    Some(v) => (0..v.len())
                        .map(|i| {
                            v.get(i)
                                .filter(|x| x.is_finite())
                                .map_or(serde_json::Value::Null, serde_json::Value::from)
                        })
                        .collect(),
                    None => self
                        .strs(n)
                        .unwrap_or_default()
                        .into_iter()
                        .map(serde_json::Value::from)
                        .collect(),
                }
            })
            .collect();
        (0..self.df.height())
            .map(|i| {
                names
                    .iter()
                    .zip(&cols)
                    .map(|(n, c)| {
                        (
                            n.clone(),
                            c.get(i).cloned().unwrap_or(serde_json::Value::Null),
                        )
                    })
                    .collect()
            })
            .collect()
    }
}
