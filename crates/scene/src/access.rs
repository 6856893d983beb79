//! What a scene's reader may touch: the directories its files must lie in (a job's allowed
//! root, after symlinks are followed) and the largest image it decodes. `lesv fuse` on a
//! user's own files reads anywhere ([`Access::default`]); jobs submitted over gRPC are
//! confined to the root their source lies under.
//!
//! Every file is checked twice: at submission ([`Access::check`], so a bad scene is
//! refused before it queues) and when it is opened ([`Access::open`]: the opened file's
//! real path, read back from `/proc/self/fd`, must lie inside a root, so a symlink
//! swapped in between cannot lead out). The error is the same whether a path outside the
//! roots exists or not: a caller learns nothing about the host's files.

use std::fs::File;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use super::SceneError;

/// The most pixels a colour, depth or feature image may have unless configured
/// otherwise (`jobs.max_image_pixels`): 100 M, past 8K video (33 M) with room to spare.
pub const DEFAULT_MAX_IMAGE_PIXELS: u64 = 100_000_000;

#[derive(Clone, Debug)]
pub struct Access {
    /// Canonical directories every file must lie in; empty = anywhere.
    roots: Arc<Vec<PathBuf>>,
    max_pixels: u64,
}

impl Default for Access {
    fn default() -> Self {
        Access {
            roots: Arc::new(Vec::new()),
            max_pixels: DEFAULT_MAX_IMAGE_PIXELS,
        }
    }
}

/// `path` with `.` and `..` resolved by name alone (no file system access).
fn lexical(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for part in path.components() {
        match part {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            other => out.push(other),
        }
    }
    out
}

impl Access {
    /// Files must lie in one of `roots` (canonicalised here; a root that cannot be is
    /// dropped, so it confines to nothing rather than to everything).
    pub fn confined(roots: &[PathBuf], max_pixels: u64) -> Access {
        let roots: Vec<PathBuf> = roots.iter().filter_map(|r| r.canonicalize().ok()).collect();
        // With every root unusable, a path that exists nowhere is the only "root": nothing passes.
        let roots = if roots.is_empty() {
            vec![PathBuf::from("/nonexistent/lesv/no-root")]
        } else {
            roots
        };
        Access {
            roots: Arc::new(roots),
            max_pixels,
        }
    }

    /// Anywhere, with a pixel cap.
    pub fn with_max_pixels(max_pixels: u64) -> Access {
        Access {
            max_pixels,
            ..Access::default()
        }
    }

    pub fn max_pixels(&self) -> u64 {
        self.max_pixels
    }

    pub fn is_confined(&self) -> bool {
        !self.roots.is_empty()
    }

    /// Whether `canonical` (a canonical path) lies in a root.
    pub fn contains(&self, canonical: &Path) -> bool {
        !self.is_confined() || self.roots.iter().any(|r| canonical.starts_with(r))
    }

    fn outside(&self, path: &Path) -> SceneError {
        SceneError::Outside {
            path: path.into(),
            roots: self
                .roots
                .iter()
                .map(|r| r.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
        }
    }

    /// Refuses `path` unless it names an existing file inside a root (symlinks followed).
    pub fn check(&self, path: &Path) -> Result<(), SceneError> {
        if !self.is_confined() {
            return Ok(());
        }
        if !self.contains(&lexical(path)) {
            return Err(self.outside(path));
        }
        match path.canonicalize() {
            Ok(real) if self.contains(&real) => Ok(()),
            _ => Err(self.outside(path)),
        }
    }

    /// Opens `path` for reading; when confined, only if the file opened lies in a root.
    pub fn open(&self, path: &Path) -> Result<File, SceneError> {
        if !self.is_confined() {
            return File::open(path).map_err(|e| SceneError::io(path, e));
        }
        if !self.contains(&lexical(path)) {
            return Err(self.outside(path));
        }
        // Non-blocking, so a FIFO planted in the scene cannot hang the worker on open (it
        // is then refused as not a regular file); regular files read as usual.
        let file = {
            use std::os::unix::fs::OpenOptionsExt;
            std::fs::OpenOptions::new()
                .read(true)
                .custom_flags(libc::O_NONBLOCK)
                .open(path)
                .map_err(|_| self.outside(path))?
        };
        let real = opened_path(&file).ok_or_else(|| self.outside(path))?;
        if !self.contains(&real) || !file.metadata().is_ok_and(|m| m.is_file()) {
            return Err(self.outside(path));
        }
        Ok(file)
    }

    /// Reads the whole of `path` (see [`Access::open`]).
    pub fn read(&self, path: &Path) -> Result<Vec<u8>, SceneError> {
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut self.open(path)?, &mut bytes)
            .map_err(|e| SceneError::io(path, e))?;
        Ok(bytes)
    }

    /// Refuses an image of `width x height` above the pixel cap, before it is decoded.
    pub fn check_pixels(&self, path: &Path, width: u64, height: u64) -> Result<(), SceneError> {
        let pixels = width.saturating_mul(height);
        if pixels > self.max_pixels {
            return Err(SceneError::BadFile {
                path: path.into(),
                reason: format!(
                    "{width} x {height} is {pixels} pixels, more than the {} allowed (jobs.max_image_pixels); downscale the image",
                    self.max_pixels
                ),
            });
        }
        Ok(())
    }
}

/// The real path of an open file (the kernel's view, symlinks resolved).
fn opened_path(file: &File) -> Option<PathBuf> {
    use std::os::fd::AsRawFd;
    std::fs::read_link(format!("/proc/self/fd/{}", file.as_raw_fd())).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confined_reads_stay_inside_the_root_whatever_the_path_or_links_say() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().join("root");
        std::fs::create_dir_all(root.join("scene")).unwrap();
        std::fs::write(root.join("scene/in.txt"), "in").unwrap();
        std::fs::write(tmp.path().join("secret.txt"), "out").unwrap();
        std::os::unix::fs::symlink(tmp.path().join("secret.txt"), root.join("scene/link.txt"))
            .unwrap();
        std::os::unix::fs::symlink(tmp.path(), root.join("scene/dirlink")).unwrap();
        let access = Access::confined(std::slice::from_ref(&root), 10);
        let scene = root.canonicalize().unwrap().join("scene");
        assert_eq!(access.read(&scene.join("in.txt")).unwrap(), b"in");
        access.check(&scene.join("in.txt")).unwrap();
        let refused = |p: PathBuf| {
            let open = access.open(&p).unwrap_err().to_string();
            let check = access.check(&p).unwrap_err().to_string();
            assert!(
                open.contains("not a readable file inside the allowed root"),
                "{open}"
            );
            assert_eq!(open, check);
            open
        };
        refused(scene.join("../../secret.txt"));
        refused(tmp.path().join("secret.txt"));
        refused(scene.join("link.txt"));
        refused(scene.join("dirlink/secret.txt"));
        // Missing outside and existing outside read the same (nothing is revealed).
        let a = refused(scene.join("dirlink/secret.txt"));
        let b = refused(scene.join("dirlink/no-such-file.txt"));
        assert_eq!(
            a.replace("secret.txt", "X"),
            b.replace("no-such-file.txt", "X")
        );
        // A FIFO inside the root is refused at once, not waited on.
        let fifo = scene.join("pipe.png");
        let c = std::ffi::CString::new(fifo.to_str().unwrap()).unwrap();
        assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
        assert!(access.open(&fifo).is_err());
        // Unconfined, anything goes.
        assert_eq!(
            Access::default().read(&scene.join("link.txt")).unwrap(),
            b"out"
        );
        assert!(access.check_pixels(Path::new("p"), 5, 2).is_ok());
        assert!(access.check_pixels(Path::new("p"), 5, 3).is_err());
    }
}
