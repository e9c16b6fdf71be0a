//! Output files: a command that writes a file refuses one that exists, or one in the folder of
//! the shipped policies, unless told `--force`; it checks that before its work starts, and
//! replaces a file only by renaming a complete one over it. Standard output is written with
//! [`outln!`](crate::outln), which returns a write error (a full disk) instead of panicking;
//! [`report`](crate::report) exits quietly when the error is a closed pipe.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// A number in a command's summary: six decimals (`10.870021`), or six significant digits in
/// scientific notation from 10¹⁵ on (`4.444282e307`), so that no value prints as hundreds of
/// digits.
pub fn six(x: f64) -> String {
    if x.is_finite() && x.abs() >= 1e15 {
        format!("{x:.6e}")
    } else {
        format!("{x:.6}")
    }
}

/// A write to standard output failed (a full disk, a closed pipe): the command stops with this
/// error.
#[derive(Debug)]
pub struct StdoutError(pub std::io::Error);

impl std::fmt::Display for StdoutError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "cannot write to standard output: {}", self.0)
    }
}

impl std::error::Error for StdoutError {}

/// Writes one line on standard output and flushes it, returning the write error instead of
/// panicking as `println!` does; use it through [`outln!`](crate::outln).
pub fn write_line(line: std::fmt::Arguments<'_>) -> std::result::Result<(), StdoutError> {
    let mut out = std::io::stdout().lock();
    out.write_fmt(line)
        .and_then(|()| out.write_all(b"\n"))
        .and_then(|()| out.flush())
        .map_err(StdoutError)
}

/// Whether `error` is a write to standard output that failed because its reader went away
/// (`bps … | head`): a command then stops quietly, as standard Unix tools do.
pub fn is_closed_pipe(error: &anyhow::Error) -> bool {
    error.chain().any(|cause| {
        cause
            .downcast_ref::<StdoutError>()
            .is_some_and(|e| e.0.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

/// A file a command is going to write, checked up front.
#[derive(Debug)]
pub struct NewFile {
    path: PathBuf,
    force: bool,
}

impl NewFile {
    /// Checks that `path` can be written: not a directory, in a folder that exists, and,
    /// unless `force`, neither an existing file nor in a folder that holds the shipped
    /// policies.
    pub fn check(path: &Path, force: bool) -> Result<Self> {
        let shown = path.display();
        if path.is_dir() {
            bail!("{shown} is a directory: give the path of a file to write");
        }
        let parent = path.parent().filter(|p| !p.as_os_str().is_empty());
        if let Some(parent) = parent {
            if !parent.is_dir() {
                bail!(
                    "cannot write {shown}: the folder {} does not exist",
                    parent.display()
                );
            }
        }
        if !force && (path.exists() || path.is_symlink()) {
            bail!("{shown} already exists: pass --force to replace it");
        }
        // A folder holding the shipped policies is a checkout's data/policies/ (or a copy).
        let folder = parent.unwrap_or(Path::new("."));
        if !force && crate::shipped::embedded_names().any(|name| folder.join(name).exists()) {
            bail!(
                "{} holds the shipped policies (data/policies/): pass --force to write {shown} \
                 there",
                folder.display()
            );
        }
        Ok(Self {
            path: path.to_owned(),
            force,
        })
    }

    /// Writes `bytes`: into a new file, or with `force` by renaming a complete temporary file
    /// over the old one, so that an interrupted write never leaves half a file.
    pub fn write(&self, bytes: &[u8]) -> Result<()> {
        let shown = self.path.display();
        if !self.force {
            let mut file = std::fs::File::create_new(&self.path).map_err(|e| {
                if e.kind() == std::io::ErrorKind::AlreadyExists {
                    anyhow::anyhow!("{shown} already exists: pass --force to replace it")
                } else {
                    anyhow::anyhow!("cannot create {shown}: {e}")
                }
            })?;
            return file
                .write_all(bytes)
                .with_context(|| format!("cannot write {shown}"));
        }
        let name = self.path.file_name().unwrap_or_default().to_string_lossy();
        let temporary = self
            .path
            .with_file_name(format!(".{name}.{}.tmp", std::process::id()));
        std::fs::write(&temporary, bytes)
            .with_context(|| format!("cannot write {}", temporary.display()))?;
        std::fs::rename(&temporary, &self.path).map_err(|e| {
            let _ = std::fs::remove_file(&temporary);
            anyhow::anyhow!("cannot replace {shown}: {e}")
        })
    }
}
