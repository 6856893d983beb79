use std::path::PathBuf;

/// Everything that can go wrong reading or writing a volume. Each variant names the file
/// and says what to do; none of them is ever a panic or a silently wrong answer.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    // The cause is in the message, not chained as a source, so `{:#}` prints it once.
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error(
        "{path}: not a LESV shard (bad magic); the file is corrupt or not part of a volume: re-run `lesv fuse` or restore it from a packed copy"
    )]
    BadMagic { path: PathBuf },
    #[error(
        "{path}: shard format version {found} is not supported (this build reads version {supported}); re-fuse the scene with this version of lesv"
    )]
    UnsupportedVersion {
        path: PathBuf,
        found: u32,
        supported: u32,
    },
    #[error(
        "{path}: truncated: {what} needs {needed} bytes but the file has {actual}; the copy is incomplete: re-copy or re-fuse the scene"
    )]
    Truncated {
        path: PathBuf,
        what: String,
        needed: u64,
        actual: u64,
    },
    #[error(
        "{path}: checksum mismatch in {what} (stored {stored:08x}, computed {computed:08x}); the data is corrupt: re-fuse the scene or restore it from a packed copy"
    )]
    ChecksumMismatch {
        path: PathBuf,
        what: String,
        stored: u32,
        computed: u32,
    },
    #[error("{path}: malformed shard: {reason}")]
    MalformedShard { path: PathBuf, reason: String },
    #[error("{path}: invalid manifest: {reason}")]
    InvalidManifest { path: PathBuf, reason: String },
    #[error(
        "{path}: disagrees with its manifest: {what}; the volume mixes files of different writes: re-fuse the scene"
    )]
    ManifestMismatch { path: PathBuf, what: String },
    #[error("{path}: scene already exists; pass --force (or `replace`) to replace it")]
    AlreadyExists { path: PathBuf },
    #[error("invalid volume data: {0}")]
    InvalidInput(String),
}

impl VolumeError {
    pub(crate) fn io(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> VolumeError {
        let path = path.into();
        move |cause| VolumeError::Io { path, cause }
    }

    /// True when the error means the bytes on disk are damaged (gRPC `DATA_LOSS`), as
    /// opposed to a missing file or a bad request.
    pub fn is_corruption(&self) -> bool {
        matches!(
            self,
            VolumeError::BadMagic { .. }
                | VolumeError::Truncated { .. }
                | VolumeError::ChecksumMismatch { .. }
                | VolumeError::MalformedShard { .. }
                | VolumeError::InvalidManifest { .. }
                | VolumeError::ManifestMismatch { .. }
        )
    }
}

pub type Result<T, E = VolumeError> = std::result::Result<T, E>;
