//! The files a run writes — telemetry, statistics, the deadline-miss log — opened by
//! [`preflight`] before a driver is opened or armed, and the writers that keep them whole
//! when the disk fills: [`RecordFile`] ends on a record boundary, [`StatsFile`] writes
//! into space reserved at the start.
//!
//! Invariant: when [`preflight`] returns, every output is open for writing, no two of them
//! and the configuration are the same file, and no existing file was truncated unless the
//! caller asked (`--force`, or `{run}` in a name, which picks the first free run number).

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, OpenOptionsExt};
use std::path::{Path, PathBuf};

/// Space reserved for the statistics document (bytes): four times its usual size.
pub const STATS_RESERVE: u64 = 16 * 1024;

/// Which output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The telemetry CSV.
    Telemetry,
    /// The statistics JSON.
    Stats,
    /// The deadline-miss log (JSON lines, appended).
    MissLog,
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Role::Telemetry => "telemetry",
            Role::Stats => "stats",
            Role::MissLog => "deadline log",
        })
    }
}

/// An output that cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("{role} {}: {message}", path.display())]
pub struct OutputError {
    /// Which output.
    pub role: Role,
    /// Its path.
    pub path: PathBuf,
    /// What is wrong.
    pub message: String,
}

/// What a run asks to write.
#[derive(Debug, Clone, Default)]
pub struct Request {
    /// The configuration file, which no output may be.
    pub config: PathBuf,
    /// Telemetry CSV.
    pub telemetry: Option<PathBuf>,
    /// Statistics JSON.
    pub stats: Option<PathBuf>,
    /// Deadline-miss log.
    pub miss_log: Option<PathBuf>,
    /// Overwrite existing telemetry and statistics.
    pub force: bool,
}

/// The outputs, open.
#[derive(Debug, Default)]
pub struct Opened {
    /// Telemetry, empty.
    pub telemetry: Option<RecordFile>,
    /// Statistics, with its space reserved.
    pub stats: Option<StatsFile>,
    /// The miss log, positioned at its end.
    pub miss_log: Option<RecordFile>,
    /// The files that did not exist before: a run that fails before it starts removes
    /// them, so that its retry does not find them in the way.
    pub created: Vec<PathBuf>,
}

impl Opened {
    /// Removes the files this run created (it failed before it started).
    pub fn discard_created(&mut self) {
        for p in self.created.drain(..) {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// The placeholder that makes a run-numbered name.
pub const RUN_PLACEHOLDER: &str = "{run}";

/// Checks and opens every output of `req`.
pub fn preflight(req: &Request) -> Result<Opened, OutputError> {
    let numbered = number_runs(req);
    let outputs: Vec<(Role, PathBuf)> = [
        (Role::Telemetry, numbered.telemetry.clone()),
        (Role::Stats, numbered.stats.clone()),
        (Role::MissLog, numbered.miss_log.clone()),
    ]
    .into_iter()
    .filter_map(|(r, p)| p.map(|p| (r, p)))
    .collect();
    let config_id = identity(&req.config);
    for (i, (role, path)) in outputs.iter().enumerate() {
        let err = |message: String| OutputError {
            role: *role,
            path: path.clone(),
            message,
        };
        let id = identity(path);
        if id.same(&config_id) {
            return Err(err(format!(
                "is the configuration file {}; it would be overwritten",
                req.config.display()
            )));
        }
        for (other_role, other) in &outputs[..i] {
            if id.same(&identity(other)) {
                return Err(err(format!(
                    "is also the {other_role} output; give each output its own file"
                )));
            }
        }
    }
    let mut opened = Opened::default();
    for (role, path) in outputs {
        if !path.exists() {
            opened.created.push(path.clone());
        }
        match role {
            Role::Telemetry => {
                RecordFile::create(role, &path, req.force).map(|f| opened.telemetry = Some(f))
            }
            Role::Stats => StatsFile::create(&path, req.force).map(|f| opened.stats = Some(f)),
            Role::MissLog => RecordFile::append(role, &path).map(|f| opened.miss_log = Some(f)),
        }
        .inspect_err(|_| opened.discard_created())?;
    }
    Ok(opened)
}

/// `req` with `{run}` replaced by the first run number (0001, 0002, ...) for which no
/// numbered output exists yet.
fn number_runs(req: &Request) -> Request {
    let has = |p: &Option<PathBuf>| {
        p.as_ref()
            .is_some_and(|p| p.to_string_lossy().contains(RUN_PLACEHOLDER))
    };
    if !has(&req.telemetry) && !has(&req.stats) && !has(&req.miss_log) {
        return req.clone();
    }
    let with = |p: &Option<PathBuf>, n: u32| {
        p.as_ref().map(|p| {
            PathBuf::from(
                p.to_string_lossy()
                    .replace(RUN_PLACEHOLDER, &format!("{n:04}")),
            )
        })
    };
    let mut n = 1;
    loop {
        let candidate = Request {
            telemetry: with(&req.telemetry, n),
            stats: with(&req.stats, n),
            miss_log: with(&req.miss_log, n),
            ..req.clone()
        };
        let taken = [&req.telemetry, &req.stats, &req.miss_log]
            .iter()
            .zip([&candidate.telemetry, &candidate.stats, &candidate.miss_log])
            .any(|(orig, p)| has(orig) && p.as_ref().is_some_and(|p| p.exists()));
        if !taken || n == u32::MAX {
            return candidate;
        }
        n += 1;
    }
}

/// What makes two paths the same file: the inode if it exists, else the canonical parent
/// directory and the name.
#[derive(Debug, PartialEq)]
struct Identity {
    inode: Option<(u64, u64)>,
    canonical: Option<PathBuf>,
}

impl Identity {
    fn same(&self, other: &Identity) -> bool {
        (self.inode.is_some() && self.inode == other.inode)
            || (self.canonical.is_some() && self.canonical == other.canonical)
    }
}

/// Whether `a` and `b` name the same file: one path, a symlink to the other, or a hard
/// link (or, where neither exists yet, the same name in the same directory).
pub fn same_file(a: &Path, b: &Path) -> bool {
    identity(a).same(&identity(b))
}

fn identity(path: &Path) -> Identity {
    let inode = std::fs::metadata(path).ok().map(|m| (m.dev(), m.ino()));
    let canonical = std::fs::canonicalize(path).ok().or_else(|| {
        let parent = match path.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        Some(std::fs::canonicalize(parent).ok()?.join(path.file_name()?))
    });
    Identity { inode, canonical }
}

fn open_error(role: Role, path: &Path, e: std::io::Error) -> OutputError {
    let message = match e.kind() {
        std::io::ErrorKind::AlreadyExists => format!(
            "exists; pass --force to overwrite it, or put {RUN_PLACEHOLDER} in the name for a run-numbered file"
        ),
        std::io::ErrorKind::NotFound => {
            "cannot be created: its directory does not exist".to_string()
        }
        _ => format!("cannot be opened for writing: {e}"),
    };
    OutputError {
        role,
        path: path.to_path_buf(),
        message,
    }
}

/// Existing and not a regular file (`/dev/null`, a terminal): written, never truncated.
fn is_special(path: &Path) -> bool {
    std::fs::metadata(path).is_ok_and(|m| {
        let t = m.file_type();
        t.is_char_device() || t.is_fifo() || t.is_socket()
    })
}

/// A file of newline-terminated records that, when a write fails, is cut back to the end
/// of its last complete record.
#[derive(Debug)]
pub struct RecordFile {
    role: Role,
    path: PathBuf,
    file: File,
    /// Bytes of complete records on disk.
    committed: u64,
    /// Records on disk, and records queued behind them.
    records: u64,
    pending_records: u64,
    pending: Vec<u8>,
    regular: bool,
}

/// Bytes gathered before a write.
const CHUNK: usize = 64 * 1024;
/// Largest probe write of [`RecordFile::ensure_room`]: a few rows.
const PROBE: usize = 4096;

impl RecordFile {
    fn create(role: Role, path: &Path, force: bool) -> Result<Self, OutputError> {
        let special = is_special(path);
        let mut o = OpenOptions::new();
        o.write(true).custom_flags(libc::O_NONBLOCK);
        if special {
            // Nothing to truncate.
        } else if force {
            o.create(true).truncate(true);
        } else {
            o.create_new(true);
        }
        let file = o.open(path).map_err(|e| open_error(role, path, e))?;
        Ok(Self::wrap(role, path, file, 0, !special))
    }

    fn append(role: Role, path: &Path) -> Result<Self, OutputError> {
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(|e| open_error(role, path, e))?;
        let meta = file.metadata().map_err(|e| open_error(role, path, e))?;
        Ok(Self::wrap(role, path, file, meta.len(), meta.is_file()))
    }

    /// Reopens the file at its path for appending (SIGHUP after a log rotation).
    pub fn reopen(&mut self) -> Result<(), OutputError> {
        self.flush()?;
        *self = Self::append(self.role, &self.path)?;
        Ok(())
    }

    fn wrap(role: Role, path: &Path, file: File, committed: u64, regular: bool) -> Self {
        // Back to blocking writes: O_NONBLOCK only kept the open from waiting on a FIFO.
        // SAFETY: F_SETFL on a descriptor this File owns.
        unsafe {
            use std::os::fd::AsRawFd;
            let fd = file.as_raw_fd();
            let flags = libc::fcntl(fd, libc::F_GETFL);
            if flags >= 0 {
                libc::fcntl(fd, libc::F_SETFL, flags & !libc::O_NONBLOCK);
            }
        }
        RecordFile {
            role,
            path: path.to_path_buf(),
            file,
            committed,
            records: 0,
            pending_records: 0,
            pending: Vec::with_capacity(CHUNK * 2),
            regular,
        }
    }

    /// The path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Refuses a file whose file system cannot take `need` more bytes (`what` says what
    /// they are for): its free space by `statvfs`, then a probe write of the first rows'
    /// worth of them, taken back at once. A run is refused before arming, not stopped after it.
    pub fn ensure_room(&mut self, need: u64, what: &str) -> Result<(), OutputError> {
        use std::os::fd::AsRawFd;
        use std::os::unix::fs::FileExt;
        if !self.regular {
            return Ok(());
        }
        let err = |message: String| OutputError {
            role: self.role,
            path: self.path.clone(),
            message,
        };
        // SAFETY: fstatvfs on a descriptor this File owns, into a struct on our stack.
        let avail = unsafe {
            let mut s: libc::statvfs = std::mem::zeroed();
            (libc::fstatvfs(self.file.as_raw_fd(), &mut s) == 0)
                .then(|| s.f_bavail as u64 * s.f_frsize as u64)
        };
        if let Some(avail) = avail.filter(|&a| a < need) {
            return Err(err(format!(
                "its file system has {} KiB free; {what} need about {} KiB",
                avail / 1024,
                need.div_ceil(1024)
            )));
        }
        let probe = vec![b'\n'; need.clamp(1, PROBE as u64) as usize];
        let wrote = self.file.write_all_at(&probe, self.committed);
        let _ = self.file.set_len(self.committed);
        wrote.map_err(|e| err(format!("cannot take a row: {e}")))
    }

    /// Complete records on disk (those still queued not counted).
    pub fn records_on_disk(&self) -> u64 {
        self.records
    }

    /// Records queued and not yet written.
    pub fn records_queued(&self) -> u64 {
        self.pending_records
    }

    /// Queues one complete record (ending in `\n`); writes when a chunk has gathered.
    pub fn record(&mut self, bytes: &[u8]) -> Result<(), OutputError> {
        self.pending.extend_from_slice(bytes);
        self.pending_records += 1;
        if self.pending.len() >= CHUNK {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes every queued record; on failure the file is cut back to its last complete
    /// record and the error says how many bytes of records it keeps.
    pub fn flush(&mut self) -> Result<(), OutputError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        match self.file.write_all(&self.pending) {
            Ok(()) => {
                self.committed += self.pending.len() as u64;
                self.records += std::mem::take(&mut self.pending_records);
                self.pending.clear();
                Ok(())
            }
            Err(e) => {
                self.pending.clear();
                self.pending_records = 0;
                if self.regular {
                    let _ = self.file.set_len(self.committed);
                    let _ = self.file.seek(SeekFrom::Start(self.committed));
                }
                let full = matches!(
                    e.raw_os_error(),
                    Some(libc::ENOSPC | libc::EFBIG | libc::EDQUOT)
                );
                Err(OutputError {
                    role: self.role,
                    path: self.path.clone(),
                    message: format!(
                        "{}: {e}; the file ends after its last complete record ({} bytes)",
                        if full { "filled up" } else { "write failed" },
                        self.committed
                    ),
                })
            }
        }
    }
}

/// The statistics JSON: its space is reserved at the start, so a disk that fills during
/// the run still takes the final document.
#[derive(Debug)]
pub struct StatsFile {
    path: PathBuf,
    file: File,
    regular: bool,
}

impl StatsFile {
    fn create(path: &Path, force: bool) -> Result<Self, OutputError> {
        let f = RecordFile::create(Role::Stats, path, force)?;
        if f.regular {
            use std::os::fd::AsRawFd;
            // SAFETY: posix_fallocate on a descriptor this File owns.
            let rc = unsafe { libc::posix_fallocate(f.file.as_raw_fd(), 0, STATS_RESERVE as i64) };
            // A file system without fallocate (rc EOPNOTSUPP) still gets the file; a full
            // one is refused now rather than at the end of the run.
            if rc == libc::ENOSPC || rc == libc::EFBIG {
                let _ = std::fs::remove_file(path);
                return Err(OutputError {
                    role: Role::Stats,
                    path: path.to_path_buf(),
                    message: format!(
                        "cannot reserve {} KiB: {}",
                        STATS_RESERVE / 1024,
                        std::io::Error::from_raw_os_error(rc)
                    ),
                });
            }
        }
        Ok(StatsFile {
            path: f.path,
            file: f.file,
            regular: f.regular,
        })
    }

    /// The path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Writes `text` as the whole file.
    pub fn write(&mut self, text: &str) -> Result<(), OutputError> {
        let err = |e: std::io::Error| OutputError {
            role: Role::Stats,
            path: self.path.clone(),
            message: format!("write failed: {e}"),
        };
        if self.regular {
            self.file.seek(SeekFrom::Start(0)).map_err(err)?;
        }
        self.file.write_all(text.as_bytes()).map_err(err)?;
        self.file.write_all(b"\n").map_err(err)?;
        if self.regular {
            self.file.set_len(text.len() as u64 + 1).map_err(err)?;
        }
        self.file.flush().map_err(err)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("evompc-outputs-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn run_numbers_pick_the_first_free_pair() {
        let d = dir("numbers");
        std::fs::write(d.join("t-0001.csv"), "x").unwrap();
        let req = Request {
            config: d.join("c.toml"),
            telemetry: Some(d.join("t-{run}.csv")),
            stats: Some(d.join("s-{run}.json")),
            ..Request::default()
        };
        let opened = preflight(&req).unwrap();
        assert_eq!(opened.telemetry.unwrap().path(), d.join("t-0002.csv"));
        assert_eq!(opened.stats.unwrap().path(), d.join("s-0002.json"));
    }
}
