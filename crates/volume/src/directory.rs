//! Where a volume's files live, after tantivy's `Directory`: the reader, the writer and
//! packing touch files only through [`Directory`], so that another store is a new
//! sibling and not a change to them. Two siblings now:
//!
//! - [`LocalDirectory`]: the local file system, shards memory-mapped and read in place
//!   (the SIGBUS watch of `fault.rs` guards each mapping), files synced before a volume
//!   is published by one rename. What the server and the CLI use.
//! - [`RamDirectory`]: files held in memory, for tests and tools that must not touch a
//!   disk. Publishing moves a staging prefix under its final name in one step.
//!
//! Paths are whole paths (the scenes root joined with the volume's name and the file's),
//! so callers build them exactly as they do on a local disk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use memmap2::Mmap;

use crate::error::{Result, VolumeError};

/// The bytes of one file, readable in place for as long as the handle lives.
pub trait FileBytes: Send + Sync + std::fmt::Debug {
    fn bytes(&self) -> &[u8];
    /// Asks for the bytes to be read into memory ahead of use (no-op where they are).
    fn prefetch(&self) {}
    /// Lets go of this process's resident pages of the file (no-op in memory).
    fn release(&self) {}
    /// Fraction of the file resident in memory.
    fn cached_fraction(&self) -> f64 {
        1.0
    }
    /// Whether the bytes went bad under the reader (a mapped file truncated on disk):
    /// what was read from them can no longer be trusted.
    fn faulted(&self) -> bool {
        false
    }
}

/// What [`Directory::write_unsynced`] left to do: make the file durable. It may run on
/// any thread, and must have run, without error, before the file's directory is
/// published.
pub type PendingSync = Box<dyn FnOnce() -> io::Result<()> + Send>;

/// A store of volume files.
pub trait Directory: Send + Sync + std::fmt::Debug {
    /// Opens `path` for reading in place.
    fn open(&self, path: &Path) -> io::Result<Box<dyn FileBytes>>;
    /// The whole of a small file (a manifest).
    fn read(&self, path: &Path) -> io::Result<Vec<u8>> {
        Ok(self.open(path)?.bytes().to_vec())
    }
    /// Creates `path` (replacing a file of that name) with what `fill` writes, durably
    /// once this returns; returns the file's length.
    fn write(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
    ) -> io::Result<u64>;
    /// [`write`](Self::write), except that the file is durable only once the returned
    /// [`PendingSync`] has run: a volume writer has its shards and mesh synced on another
    /// thread while it goes on, and waits for them before it publishes.
    fn write_unsynced(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
    ) -> io::Result<(u64, PendingSync)> {
        Ok((self.write(path, fill)?, Box::new(|| Ok(()))))
    }
    /// Whether a file or directory exists at `path`.
    fn exists(&self, path: &Path) -> bool;
    fn create_dir_all(&self, path: &Path) -> io::Result<()>;
    /// Creates a new directory; an error if it exists.
    fn create_dir(&self, path: &Path) -> io::Result<()>;
    fn remove_dir_all(&self, path: &Path) -> io::Result<()>;
    /// Moves the complete directory `staging` to `target` in one step, so that readers see
    /// the old volume or the new one, never a mix; with `replace` an existing `target` is
    /// swapped out and removed, without it an existing `target` is an error.
    fn publish(&self, staging: &Path, target: &Path, replace: bool) -> Result<()>;
}

/// The local file system, files memory-mapped for reading.
#[derive(Clone, Copy, Debug, Default)]
pub struct LocalDirectory;

/// A memory-mapped local file and its SIGBUS watch.
#[derive(Debug)]
struct MappedFile {
    /// Declared before `map`: it is unregistered before the mapping goes away.
    watched: crate::fault::Watched,
    map: Mmap,
}

impl FileBytes for MappedFile {
    fn bytes(&self) -> &[u8] {
        &self.map
    }

    /// One `madvise(WILLNEED)` reads ahead at most the device's readahead window (a few
    /// MiB), so the file is advised in 4 MiB pieces.
    fn prefetch(&self) {
        const PIECE: usize = 4 << 20;
        for offset in (0..self.map.len()).step_by(PIECE) {
            let len = PIECE.min(self.map.len() - offset);
            if let Err(e) = self
                .map
                .advise_range(memmap2::Advice::WillNeed, offset, len)
            {
                tracing::debug!(error = %e, "madvise(WILLNEED) failed");
                return;
            }
        }
    }

    /// `madvise(DONTNEED)` on a read-only shared file mapping: drops its page-table
    /// entries (and so this process's resident pages) without touching the file or the
    /// page cache.
    fn release(&self) {
        // SAFETY: the mapping is shared, read-only and file-backed, so DONTNEED cannot lose
        // data: the next access faults the same bytes back in from the page cache or file.
        if let Err(e) = unsafe {
            self.map
                .unchecked_advise(memmap2::UncheckedAdvice::DontNeed)
        } {
            tracing::debug!(error = %e, "madvise(DONTNEED) failed");
        }
    }

    /// Pages resident in the page cache, of all the file's pages (`mincore`).
    fn cached_fraction(&self) -> f64 {
        let page = 4096usize;
        let pages = self.map.len().div_ceil(page);
        let mut resident = vec![0u8; pages];
        // SAFETY: the mapping is live and `resident` holds one byte per page.
        let rc = unsafe {
            libc::mincore(
                self.map.as_ptr() as *mut libc::c_void,
                self.map.len(),
                resident.as_mut_ptr(),
            )
        };
        if rc != 0 || pages == 0 {
            return 0.0;
        }
        resident.iter().filter(|&&b| b & 1 == 1).count() as f64 / pages as f64
    }

    fn faulted(&self) -> bool {
        self.watched.faulted()
    }
}

/// One 64-byte block: the unit `AlignedBytes` allocates in, for its alignment.
#[derive(Clone, Copy, Debug)]
#[repr(C, align(64))]
struct Block([u8; 64]);

/// Bytes in memory that start on a 64-byte boundary, as shard columns are cast in place
/// (a `Vec<u8>` promises no alignment).
#[derive(Debug)]
struct AlignedBytes {
    blocks: Vec<Block>,
    len: usize,
}

impl AlignedBytes {
    fn new(bytes: &[u8]) -> AlignedBytes {
        let mut blocks = vec![Block([0; 64]); bytes.len().div_ceil(64)];
        for (block, chunk) in blocks.iter_mut().zip(bytes.chunks(64)) {
            block.0[..chunk.len()].copy_from_slice(chunk);
        }
        AlignedBytes {
            blocks,
            len: bytes.len(),
        }
    }

    fn bytes(&self) -> &[u8] {
        // SAFETY: `Block` is 64 plain bytes with no padding (repr(C), size 64), so the
        // blocks are `len.div_ceil(64) * 64 >= len` initialised bytes in one allocation.
        unsafe { std::slice::from_raw_parts(self.blocks.as_ptr().cast::<u8>(), self.len) }
    }
}

/// Bytes held in memory.
#[derive(Debug)]
struct HeldBytes(Arc<AlignedBytes>);

impl FileBytes for HeldBytes {
    fn bytes(&self) -> &[u8] {
        self.0.bytes()
    }
}

/// A [`Directory::write_unsynced`]'s outcome made durable now: [`Directory::write`] for a
/// store whose files sync apart from their writing.
pub(crate) fn synced(written: io::Result<(u64, PendingSync)>) -> io::Result<u64> {
    let (len, sync) = written?;
    sync()?;
    Ok(len)
}

impl Directory for LocalDirectory {
    fn open(&self, path: &Path) -> io::Result<Box<dyn FileBytes>> {
        let file = File::open(path)?;
        if file.metadata()?.len() == 0 {
            // An empty file cannot be mapped; there is nothing to watch either.
            return Ok(Box::new(HeldBytes(Arc::new(AlignedBytes::new(&[])))));
        }
        // SAFETY: lesv never rewrites a published file (writers publish new directories).
        // Someone else may: a shrunk file is caught by the SIGBUS watch (`fault.rs`),
        // changed bytes by the catalog's re-verification and the scans' range checks.
        let map = unsafe { Mmap::map(&file) }?;
        let watched = crate::fault::watch(map.as_ptr(), map.len());
        Ok(Box::new(MappedFile { watched, map }))
    }

    fn read(&self, path: &Path) -> io::Result<Vec<u8>> {
        std::fs::read(path)
    }

    fn write(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
    ) -> io::Result<u64> {
        synced(self.write_unsynced(path, fill))
    }

    fn write_unsynced(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
    ) -> io::Result<(u64, PendingSync)> {
        let mut out = BufWriter::with_capacity(1 << 20, File::create(path)?);
        fill(&mut out)?;
        let file = out.into_inner().map_err(|e| e.into_error())?;
        let len = file.metadata()?.len();
        Ok((len, Box::new(move || file.sync_all())))
    }

    fn exists(&self, path: &Path) -> bool {
        path.exists()
    }

    fn create_dir_all(&self, path: &Path) -> io::Result<()> {
        std::fs::create_dir_all(path)
    }

    fn create_dir(&self, path: &Path) -> io::Result<()> {
        std::fs::create_dir(path)
    }

    fn remove_dir_all(&self, path: &Path) -> io::Result<()> {
        std::fs::remove_dir_all(path)
    }

    fn publish(&self, staging: &Path, target: &Path, replace: bool) -> Result<()> {
        crate::writer::publish(staging, target, replace)
    }
}

/// Files in memory: whole paths to their bytes, plus the directories made.
#[derive(Debug, Default)]
pub struct RamDirectory {
    state: RwLock<RamState>,
}

#[derive(Debug, Default)]
struct RamState {
    files: BTreeMap<PathBuf, Arc<AlignedBytes>>,
    dirs: std::collections::BTreeSet<PathBuf>,
}

impl RamState {
    /// Every file and directory at or under `dir`.
    fn under(&self, dir: &Path) -> (Vec<PathBuf>, Vec<PathBuf>) {
        let files = self
            .files
            .keys()
            .filter(|p| p.starts_with(dir))
            .cloned()
            .collect();
        let dirs = self
            .dirs
            .iter()
            .filter(|p| p.starts_with(dir))
            .cloned()
            .collect();
        (files, dirs)
    }

    /// Renames everything under `from` to lie under `to`.
    fn rename_tree(&mut self, from: &Path, to: &Path) {
        let (files, dirs) = self.under(from);
        for path in files {
            let bytes = self.files.remove(&path).expect("listed");
            let rest = path.strip_prefix(from).expect("under from");
            self.files.insert(to.join(rest), bytes);
        }
        for path in dirs {
            self.dirs.remove(&path);
            let rest = path.strip_prefix(from).expect("under from");
            self.dirs.insert(to.join(rest));
        }
    }

    fn remove_tree(&mut self, dir: &Path) {
        let (files, dirs) = self.under(dir);
        for path in files {
            self.files.remove(&path);
        }
        for path in dirs {
            self.dirs.remove(&path);
        }
    }

    fn exists(&self, path: &Path) -> bool {
        self.files.contains_key(path) || self.dirs.contains(path)
    }
}

impl RamDirectory {
    pub fn new() -> RamDirectory {
        RamDirectory::default()
    }

    /// Replaces (or adds) a file's bytes, e.g. to damage a shard in a test.
    pub fn put(&self, path: &Path, bytes: Vec<u8>) {
        let mut state = self.state.write().unwrap_or_else(|p| p.into_inner());
        if let Some(parent) = path.parent() {
            state.dirs.insert(parent.to_path_buf());
        }
        state
            .files
            .insert(path.to_path_buf(), Arc::new(AlignedBytes::new(&bytes)));
    }

    /// Every file, sorted by path.
    pub fn files(&self) -> Vec<PathBuf> {
        let state = self.state.read().unwrap_or_else(|p| p.into_inner());
        state.files.keys().cloned().collect()
    }
}

fn not_found(path: &Path) -> io::Error {
    io::Error::new(
        io::ErrorKind::NotFound,
        format!("{} is not in this in-memory directory", path.display()),
    )
}

impl Directory for RamDirectory {
    fn open(&self, path: &Path) -> io::Result<Box<dyn FileBytes>> {
        let state = self.state.read().unwrap_or_else(|p| p.into_inner());
        let bytes = state.files.get(path).ok_or_else(|| not_found(path))?;
        Ok(Box::new(HeldBytes(bytes.clone())))
    }

    fn write(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn Write) -> io::Result<()>,
    ) -> io::Result<u64> {
        let parent = path.parent().unwrap_or(Path::new(""));
        if !self.exists(parent) {
            return Err(not_found(parent));
        }
        let mut bytes = Vec::new();
        fill(&mut bytes)?;
        let len = bytes.len() as u64;
        self.put(path, bytes);
        Ok(len)
    }

    fn exists(&self, path: &Path) -> bool {
        let state = self.state.read().unwrap_or_else(|p| p.into_inner());
        state.exists(path)
    }

    fn create_dir_all(&self, path: &Path) -> io::Result<()> {
        let mut state = self.state.write().unwrap_or_else(|p| p.into_inner());
        for dir in path.ancestors() {
            state.dirs.insert(dir.to_path_buf());
        }
        Ok(())
    }

    fn create_dir(&self, path: &Path) -> io::Result<()> {
        let mut state = self.state.write().unwrap_or_else(|p| p.into_inner());
        if state.exists(path) {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                format!("{} exists", path.display()),
            ));
        }
        state.dirs.insert(path.to_path_buf());
        Ok(())
    }

    fn remove_dir_all(&self, path: &Path) -> io::Result<()> {
        let mut state = self.state.write().unwrap_or_else(|p| p.into_inner());
        if !state.exists(path) {
            return Err(not_found(path));
        }
        state.remove_tree(path);
        Ok(())
    }

    fn publish(&self, staging: &Path, target: &Path, replace: bool) -> Result<()> {
        // One lock: readers see the old tree or the new one.
        let mut state = self.state.write().unwrap_or_else(|p| p.into_inner());
        if state.exists(target) {
            if !replace {
                return Err(VolumeError::AlreadyExists {
                    path: target.into(),
                });
            }
            state.remove_tree(target);
        }
        state.rename_tree(staging, target);
        Ok(())
    }
}
