//! `uvonav compare-evals A B`: two evaluations of the same episodes, episode by episode (won,
//! lost, the sign test, paired SPL differences: `eval::compare`).

use crate::eval::compare::compare;
use crate::eval::report::read_csv;
use anyhow::{bail, Result};
use clap::Parser;
use std::path::{Path, PathBuf};

#[derive(Parser)]
pub struct Args {
    /// The first evaluation: an `uvonav eval --out` folder or its `episodes.csv`.
    a: PathBuf,
    /// The second evaluation, compared against the first (B - A).
    b: PathBuf,
}

fn episodes_csv(p: &Path) -> PathBuf {
    if p.is_dir() {
        p.join("episodes.csv")
    } else {
        p.to_path_buf()
    }
}

pub fn run(args: Args) -> Result<()> {
    let a = read_csv(&episodes_csv(&args.a))?;
    let b = read_csv(&episodes_csv(&args.b))?;
    let Some(c) = compare(&a, &b) else {
        bail!(
            "{} and {} share no episode (matched by scene and episode id)",
            args.a.display(),
            args.b.display()
        );
    };
    for line in c.lines(&args.a.display().to_string(), &args.b.display().to_string()) {
        println!("{line}");
    }
    Ok(())
}
