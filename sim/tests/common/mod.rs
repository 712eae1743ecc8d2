//! Test support shared by the simulator's integration tests.

use std::ops::Deref;
use std::path::{Path, PathBuf};

/// A unique empty directory under the temp directory, removed (with what is in it) when
/// dropped; it derefs to its path.
pub struct TempDir(PathBuf);

impl TempDir {
    /// Create one named after `stem`, the process and the time.
    pub fn new(stem: &str) -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir =
            std::env::temp_dir().join(format!("radiovis-{stem}-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Deref for TempDir {
    type Target = Path;

    fn deref(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
