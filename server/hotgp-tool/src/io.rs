//! JSON helpers shared by the subcommands: matrices as lists of rows.

use anyhow::{bail, Context};
use std::path::PathBuf;

use faer::{Mat, MatRef};

/// Rows of numbers into a matrix (all rows the same length).
pub fn to_mat(rows: &[Vec<f64>], what: &str) -> anyhow::Result<Mat<f64>> {
    let n = rows.len();
    let d = rows.first().map_or(0, |r| r.len());
    if rows.iter().any(|r| r.len() != d) {
        bail!("{what}: rows of unequal length");
    }
    Ok(Mat::from_fn(n, d, |i, j| rows[i][j]))
}

/// A matrix as rows.
pub fn from_mat(m: MatRef<'_, f64>) -> Vec<Vec<f64>> {
    (0..m.nrows())
        .map(|i| (0..m.ncols()).map(|j| m[(i, j)]).collect())
        .collect()
}

/// Read and parse a JSON file.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> anyhow::Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))
}

/// Write a value as JSON.
pub fn write_json<T: serde::Serialize>(path: &std::path::Path, value: &T) -> anyhow::Result<()> {
    let text = serde_json::to_string(value)?;
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Per-point blocks of a prediction as nested lists.
pub fn blocks(p: &hotgp_model::Prediction) -> (Vec<Vec<f64>>, Vec<Vec<Vec<f64>>>) {
    let t = p.t;
    let mean = (0..p.n).map(|i| p.mean_of(i).to_vec()).collect();
    let cov = (0..p.n)
        .map(|i| p.cov_of(i).chunks(t).map(|r| r.to_vec()).collect())
        .collect();
    (mean, cov)
}

/// `--input IN.json --output OUT.json`: the arguments of every JSON subcommand.
#[derive(clap::Args)]
pub struct JsonPaths {
    /// Input JSON file.
    #[arg(long)]
    pub input: PathBuf,
    /// Output JSON file.
    #[arg(long)]
    pub output: PathBuf,
}
