//! What the library's entry points share with every caller: how an
//! argument is spelled in an error (the command line's `--init-range`, the
//! Python package's `init_range`), and the check of an output file made
//! before any work.
//!
//! The requests themselves live beside what they run:
//! [`crate::train::request`], [`crate::eval::request`], [`crate::bench`],
//! [`crate::simulate::run`].

use std::path::{Path, PathBuf};
use thiserror::Error;

/// How the caller names arguments, so that an error names the one the
/// user typed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Spelling {
    /// Command-line flags: `--init-range`.
    #[default]
    Flag,
    /// Python keyword arguments: `init_range`.
    Keyword,
}

impl Spelling {
    /// The argument whose keyword is `keyword` (snake case), as this
    /// caller spells it.
    pub fn arg(self, keyword: &str) -> String {
        match self {
            Spelling::Flag => format!("--{}", keyword.replace('_', "-")),
            Spelling::Keyword => keyword.to_string(),
        }
    }
}

/// An output file that cannot be written.
#[derive(Debug, Error, PartialEq)]
pub enum OutputError {
    #[error("{arg} {} is a directory; give a file name", path.display())]
    IsDirectory { arg: String, path: PathBuf },
    #[error("{arg} {}: the directory {} does not exist", path.display(), dir.display())]
    NoDirectory {
        arg: String,
        path: PathBuf,
        dir: PathBuf,
    },
}

/// Check, before any work, that `path` can be written: its directory
/// exists and it is not itself a directory. `arg` names the argument in
/// the error.
pub fn check_output(arg: String, path: &Path) -> Result<(), OutputError> {
    if path.is_dir() {
        return Err(OutputError::IsDirectory {
            arg,
            path: path.to_path_buf(),
        });
    }
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(OutputError::NoDirectory {
            arg,
            path: path.to_path_buf(),
            dir: dir.to_path_buf(),
        });
    }
    Ok(())
}

/// SUMO's seeds: a 32-bit signed int.
pub const MAX_SUMO_SEED: u64 = i32::MAX as u64;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings() {
        assert_eq!(Spelling::Flag.arg("init_range"), "--init-range");
        assert_eq!(Spelling::Keyword.arg("init_range"), "init_range");
        assert_eq!(Spelling::Flag.arg("seeds"), "--seeds");
    }

    #[test]
    fn output_checks_name_the_argument() {
        let tmp = tempfile::tempdir().unwrap();
        let e = check_output("--output".into(), tmp.path()).unwrap_err();
        assert_eq!(
            e.to_string(),
            format!(
                "--output {} is a directory; give a file name",
                tmp.path().display()
            )
        );
        let p = tmp.path().join("no/x.json");
        let e = check_output("output".into(), &p).unwrap_err().to_string();
        assert!(
            e.starts_with("output ") && e.contains("does not exist"),
            "{e}"
        );
        check_output("--output".into(), &tmp.path().join("x.json")).unwrap();
        check_output("--output".into(), Path::new("x.json")).unwrap();
    }
}
