//! The content-addressed artifact store: every blob lives at `blobs/<ab>/<blake3 hex>` under
//! the artifact folder, named by its own hash, so a path is never built from anything a client
//! sent.
//!
//! * **Writes are atomic.** An upload streams into `tmp/`, is hashed on the way, fsynced,
//!   checked against the hash the worker claimed (a mismatch stores nothing), renamed into
//!   place and the folder fsynced. A blob that already exists is not rewritten.
//! * **Reads are checked.** [`BlobStore::verify`] re-hashes a blob before it is served; one
//!   that no longer matches its name is reported ([`BlobError::Corrupt`]), never served.
//! * **Full or unwritable storage** (`ENOSPC`, `EDQUOT`, `EROFS`, `EACCES`, `EPERM`) is its own
//!   error, answered as 507 with the operating system's reason; the temporary file is removed
//!   and nothing already stored is touched.
//! * **Fault injection.** With `SHEARFLOW_FAULT_INJECTION=1` in the server's environment an
//!   admin may switch blob writes to fail as if the disk were full or read-only
//!   (`PUT /v1/admin/faults`, see `docs/artifacts.md`), so tests need neither root nor a full
//!   disk. The switch is checked on every write, before anything is created.

use std::io::ErrorKind;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU8, Ordering};

use axum::body::Body;
use futures_util::StreamExt;
use serde::{Deserialize, Serialize};
use tokio::io::AsyncWriteExt;

/// Errors of the blob store.
#[derive(Debug, thiserror::Error)]
pub enum BlobError {
    /// The body does not hash to the claimed value; nothing was stored.
    #[error("the body hashes to {actual}, not {claimed}")]
    HashMismatch {
        /// What the uploader said.
        claimed: String,
        /// What the bytes are.
        actual: String,
    },
    /// The body is larger than allowed; nothing was stored.
    #[error("artifacts may be at most {max} bytes")]
    TooLarge {
        /// The limit.
        max: u64,
    },
    /// The body could not be read from the client.
    #[error("reading the upload: {0}")]
    Body(String),
    /// The storage is full (`ENOSPC`, `EDQUOT`).
    #[error("the artifact store is full: {0}")]
    Full(#[source] std::io::Error),
    /// The storage refuses writes (read-only file system, permissions).
    #[error("the artifact store refuses writes: {0}")]
    Unwritable(#[source] std::io::Error),
    /// A stored blob no longer matches its hash.
    #[error("stored blob {hash} is corrupt: its content hashes to {actual}")]
    Corrupt {
        /// Its name (the hash it was stored under).
        hash: String,
        /// What its bytes hash to now.
        actual: String,
    },
    /// A stored path is not inside the store.
    #[error("stored path {0:?} is not inside the artifact store")]
    OutsideStore(String),
    /// Any other I/O failure.
    #[error("{context}: {source}")]
    Io {
        /// What was being done.
        context: String,
        /// Cause.
        #[source]
        source: std::io::Error,
    },
}

impl BlobError {
    fn io(context: impl Into<String>, source: std::io::Error) -> Self {
        match source.kind() {
            ErrorKind::StorageFull | ErrorKind::QuotaExceeded => BlobError::Full(source),
            ErrorKind::ReadOnlyFilesystem | ErrorKind::PermissionDenied => {
                BlobError::Unwritable(source)
            }
            _ => BlobError::Io {
                context: context.into(),
                source,
            },
        }
    }
}

/// A fault the store can be told to simulate on writes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum WriteFault {
    /// Writes fail with `ENOSPC` (no space left on device).
    Full,
    /// Writes fail with `EROFS` (read-only file system).
    ReadOnly,
}

impl WriteFault {
    fn error(self) -> std::io::Error {
        match self {
            // The raw errno values of Linux, so the message is the system's own.
            WriteFault::Full => std::io::Error::from_raw_os_error(28),
            WriteFault::ReadOnly => std::io::Error::from_raw_os_error(30),
        }
    }
}

/// A blob as stored.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StoredBlob {
    /// `blake3:` + hex.
    pub blake3: String,
    /// Size in bytes.
    pub bytes: u64,
    /// Path relative to the artifact folder.
    pub stored_as: String,
}

/// The store under one artifact folder.
#[derive(Debug, Clone)]
pub struct BlobStore {
    root: PathBuf,
    /// 0: none, 1: full, 2: read-only.
    fault: Arc<AtomicU8>,
    /// Whether the fault switch may be used at all.
    faults_enabled: bool,
    /// Uploads hold it shared from storing a blob until its record is committed; removal of
    /// unreferenced blobs holds it exclusively, so a blob that an upload found already
    /// stored (same content) is never removed before that upload's record names it.
    gate: Arc<tokio::sync::RwLock<()>>,
}

/// The relative path of the blob with hash `hex` (64 lowercase hex digits).
fn blob_path(hex: &str) -> String {
    format!("blobs/{}/{hex}", &hex[..2])
}

/// `hex` of `blake3:hex` when it is 64 lowercase hex digits.
fn hex_of(hash: &str) -> Option<&str> {
    let hex = hash.strip_prefix("blake3:")?;
    (hex.len() == 64
        && hex
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b)))
    .then_some(hex)
}

impl BlobStore {
    /// The store under `root` (created if missing by the server at start).
    pub fn new(root: PathBuf, faults_enabled: bool) -> Self {
        Self {
            root,
            fault: Arc::new(AtomicU8::new(0)),
            faults_enabled,
            gate: Arc::new(tokio::sync::RwLock::new(())),
        }
    }

    /// Held by an upload from [`BlobStore::put`] until its record is committed.
    pub async fn hold(&self) -> tokio::sync::OwnedRwLockReadGuard<()> {
        self.gate.clone().read_owned().await
    }

    /// Whether the fault switch is enabled (`SHEARFLOW_FAULT_INJECTION=1`).
    pub fn faults_enabled(&self) -> bool {
        self.faults_enabled
    }

    /// Sets (or clears) the simulated write fault; refused unless enabled.
    pub fn set_fault(&self, fault: Option<WriteFault>) -> bool {
        if !self.faults_enabled {
            return false;
        }
        let code = match fault {
            None => 0,
            Some(WriteFault::Full) => 1,
            Some(WriteFault::ReadOnly) => 2,
        };
        self.fault.store(code, Ordering::SeqCst);
        true
    }

    /// The simulated write fault in force.
    pub fn fault(&self) -> Option<WriteFault> {
        match self.fault.load(Ordering::SeqCst) {
            1 => Some(WriteFault::Full),
            2 => Some(WriteFault::ReadOnly),
            _ => None,
        }
    }

    fn check_fault(&self, context: &str) -> Result<(), BlobError> {
        match self.fault() {
            Some(f) => Err(BlobError::io(context, f.error())),
            None => Ok(()),
        }
    }

    /// The absolute path of a stored artifact, refusing anything that would leave the store.
    pub fn path_of(&self, stored_as: &str) -> Result<PathBuf, BlobError> {
        let rel = Path::new(stored_as);
        let inside =
            !stored_as.is_empty() && rel.components().all(|c| matches!(c, Component::Normal(_)));
        if !inside {
            return Err(BlobError::OutsideStore(stored_as.to_owned()));
        }
        Ok(self.root.join(rel))
    }

    /// Streams `body` into the store, checking it against `claimed` (`blake3:<hex>`).
    pub async fn put(&self, body: Body, claimed: &str, max: u64) -> Result<StoredBlob, BlobError> {
        let tmp_dir = self.root.join("tmp");
        self.check_fault("creating a temporary file")?;
        tokio::fs::create_dir_all(&tmp_dir)
            .await
            .map_err(|e| BlobError::io(format!("creating {}", tmp_dir.display()), e))?;
        let tmp = tmp_dir.join(format!("upload-{}", crate::auth::random_hex(12)));
        let result = self.receive(body, &tmp, claimed, max).await;
        match result {
            Ok(blob) => Ok(blob),
            Err(e) => {
                let _ = tokio::fs::remove_file(&tmp).await;
                Err(e)
            }
        }
    }

    async fn receive(
        &self,
        body: Body,
        tmp: &Path,
        claimed: &str,
        max: u64,
    ) -> Result<StoredBlob, BlobError> {
        let writing = |e| BlobError::io("writing an upload", e);
        let mut file = tokio::fs::File::create(tmp).await.map_err(writing)?;
        let mut hasher = blake3::Hasher::new();
        let mut bytes = 0u64;
        let mut stream = body.into_data_stream();
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| BlobError::Body(e.to_string()))?;
            bytes += chunk.len() as u64;
            if bytes > max {
                return Err(BlobError::TooLarge { max });
            }
            hasher.update(&chunk);
            self.check_fault("writing an upload")?;
            file.write_all(&chunk).await.map_err(writing)?;
        }
        file.flush().await.map_err(writing)?;
        file.sync_all().await.map_err(writing)?;
        drop(file);
        let hex = hasher.finalize().to_hex().to_string();
        let actual = format!("blake3:{hex}");
        if actual != claimed {
            return Err(BlobError::HashMismatch {
                claimed: claimed.to_owned(),
                actual,
            });
        }
        let stored_as = blob_path(&hex);
        let dest = self.root.join(&stored_as);
        let parent = dest
            .parent()
            .expect("blob paths have a folder")
            .to_path_buf();
        self.check_fault("storing the blob")?;
        if tokio::fs::try_exists(&dest).await.unwrap_or(false) {
            // Same content, already stored (a blob never changes under its name).
            let _ = tokio::fs::remove_file(tmp).await;
        } else {
            tokio::fs::create_dir_all(&parent)
                .await
                .map_err(|e| BlobError::io(format!("creating {}", parent.display()), e))?;
            tokio::fs::rename(tmp, &dest)
                .await
                .map_err(|e| BlobError::io(format!("storing {stored_as}"), e))?;
            sync_dir(&parent).await?;
        }
        Ok(StoredBlob {
            blake3: actual,
            bytes,
            stored_as,
        })
    }

    /// Re-hashes the stored artifact `stored_as` against `blake3` (on a blocking thread).
    pub async fn verify(&self, stored_as: &str, blake3: &str) -> Result<PathBuf, BlobError> {
        let path = self.path_of(stored_as)?;
        let p = path.clone();
        let hashed = tokio::task::spawn_blocking(move || -> std::io::Result<String> {
            let mut hasher = blake3::Hasher::new();
            hasher.update_reader(std::fs::File::open(&p)?)?;
            Ok(format!("blake3:{}", hasher.finalize().to_hex()))
        })
        .await
        .map_err(|e| BlobError::Io {
            context: "hashing a blob".into(),
            source: std::io::Error::other(e.to_string()),
        })?;
        let actual = match hashed {
            Ok(h) => h,
            Err(e) if e.kind() == ErrorKind::NotFound => "missing".to_string(),
            Err(e) => {
                return Err(BlobError::Io {
                    context: format!("reading {stored_as}"),
                    source: e,
                });
            }
        };
        if actual != blake3 {
            return Err(BlobError::Corrupt {
                hash: blake3.to_owned(),
                actual,
            });
        }
        Ok(path)
    }

    /// Removes the blobs at `stored_as` paths that no record names any more (checked again
    /// here, under the exclusive gate). Only content-addressed blobs are removed; failures are
    /// logged, never fatal.
    pub async fn remove_unreferenced(&self, store: &crate::store::Store, stored_as: &[String]) {
        if stored_as.is_empty() {
            return;
        }
        let _gate = self.gate.write().await;
        for s in stored_as {
            match store.blob_referenced(s).await {
                Ok(false) => {}
                Ok(true) => continue,
                Err(e) => {
                    tracing::warn!(blob = %s, error.message = %e, "checking a pruned blob");
                    continue;
                }
            }
            let Some(hex) = s.strip_prefix("blobs/").and_then(|r| r.split('/').nth(1)) else {
                continue;
            };
            if hex_of(&format!("blake3:{hex}")).is_none() || blob_path(hex) != *s {
                continue;
            }
            match tokio::fs::remove_file(self.root.join(s)).await {
                Ok(()) => {}
                Err(e) if e.kind() == ErrorKind::NotFound => {}
                Err(e) => tracing::warn!(blob = %s, error.message = %e, "removing a pruned blob"),
            }
        }
    }
}

/// fsyncs a folder so a rename into it is durable.
async fn sync_dir(dir: &Path) -> Result<(), BlobError> {
    let d = dir.to_path_buf();
    tokio::task::spawn_blocking(move || std::fs::File::open(&d).and_then(|f| f.sync_all()))
        .await
        .map_err(|e| BlobError::Io {
            context: "syncing a folder".into(),
            source: std::io::Error::other(e.to_string()),
        })?
        .map_err(|e| BlobError::io(format!("syncing {}", dir.display()), e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hash(data: &[u8]) -> String {
        format!("blake3:{}", blake3::hash(data).to_hex())
    }

    #[tokio::test]
    async fn put_is_content_addressed_and_checked() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::new(dir.path().to_path_buf(), true);
        let data = b"t,step\n0,0\n".to_vec();
        let blob = store
            .put(Body::from(data.clone()), &hash(&data), 1 << 20)
            .await
            .unwrap();
        assert_eq!(blob.bytes, data.len() as u64);
        assert!(blob.stored_as.starts_with("blobs/"));
        assert_eq!(
            std::fs::read(dir.path().join(&blob.stored_as)).unwrap(),
            data
        );
        store.verify(&blob.stored_as, &blob.blake3).await.unwrap();
        // Same bytes again: the same blob.
        let again = store
            .put(Body::from(data.clone()), &hash(&data), 1 << 20)
            .await
            .unwrap();
        assert_eq!(again, blob);
        // A wrong claim stores nothing.
        let err = store
            .put(Body::from(b"other".to_vec()), &hash(b"else"), 1 << 20)
            .await
            .unwrap_err();
        assert!(matches!(err, BlobError::HashMismatch { .. }), "{err}");
        let err = store
            .put(Body::from(vec![0u8; 100]), &hash(&[0u8; 100]), 10)
            .await
            .unwrap_err();
        assert!(matches!(err, BlobError::TooLarge { .. }), "{err}");
        assert_eq!(
            std::fs::read_dir(dir.path().join("tmp")).unwrap().count(),
            0
        );
        // A flipped byte is found on read.
        let path = dir.path().join(&blob.stored_as);
        let mut bytes = std::fs::read(&path).unwrap();
        bytes[0] ^= 1;
        std::fs::write(&path, bytes).unwrap();
        let err = store
            .verify(&blob.stored_as, &blob.blake3)
            .await
            .unwrap_err();
        assert!(matches!(err, BlobError::Corrupt { .. }), "{err}");
    }

    #[tokio::test]
    async fn faults_fail_writes_and_keep_what_was_stored() {
        let dir = tempfile::tempdir().unwrap();
        let store = BlobStore::new(dir.path().to_path_buf(), true);
        let first = store
            .put(Body::from(b"first".to_vec()), &hash(b"first"), 100)
            .await
            .unwrap();
        assert!(store.set_fault(Some(WriteFault::Full)));
        let err = store
            .put(Body::from(b"second".to_vec()), &hash(b"second"), 100)
            .await
            .unwrap_err();
        assert!(matches!(err, BlobError::Full(_)), "{err}");
        assert!(err.to_string().contains("No space left"), "{err}");
        assert!(store.set_fault(Some(WriteFault::ReadOnly)));
        let err = store
            .put(Body::from(b"second".to_vec()), &hash(b"second"), 100)
            .await
            .unwrap_err();
        assert!(matches!(err, BlobError::Unwritable(_)), "{err}");
        store.verify(&first.stored_as, &first.blake3).await.unwrap();
        assert!(store.set_fault(None));
        store
            .put(Body::from(b"second".to_vec()), &hash(b"second"), 100)
            .await
            .unwrap();
        let off = BlobStore::new(dir.path().to_path_buf(), false);
        assert!(!off.set_fault(Some(WriteFault::Full)));
    }

    #[test]
    fn stored_paths_never_leave_the_store() {
        let store = BlobStore::new("/data/artifacts".into(), false);
        for bad in ["", "../x", "/etc/passwd", "a/../../b", "./a"] {
            assert!(store.path_of(bad).is_err(), "{bad}");
        }
        assert!(store.path_of("blobs/ab/abc").is_ok());
        assert!(store.path_of("1/1/series.csv").is_ok());
    }
}
