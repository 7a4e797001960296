//! Atomic file writes: a file is written under a temporary name in the same directory, fsynced, renamed into
//! place and the directory fsynced. A killed process leaves either the old file, no file, or a `*.tmp` that
//! nothing reads; never a partial file under the final name. Shards, the shard manifest, cache entries, data
//! cards and training checkpoints are all written through here.

use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically, creating the parent directory if needed. The error is the
/// underlying I/O error; callers name `path` in their own error type.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "file".to_string());
    let temporary = dir.join(format!(".{name}.{}.tmp", std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut file = std::fs::File::create(&temporary)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        std::fs::rename(&temporary, path)?;
        // Make the rename itself durable.
        std::fs::File::open(dir)?.sync_all()
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temporary);
    }
    result
}

/// Removes the temporaries that killed writers left in `dir` (`.NAME.PID.tmp` of a process that no
/// longer runs; on systems without `/proc` every other process's). Returns how many were removed. A
/// missing directory has none.
pub fn sweep_stale_temporaries(dir: &Path) -> std::io::Result<usize> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(0);
    };
    let mut removed = 0;
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(pid) = name
            .strip_prefix('.')
            .and_then(|n| n.strip_suffix(".tmp"))
            .and_then(|n| n.rsplit('.').next())
            .and_then(|pid| pid.parse::<u32>().ok())
        else {
            continue;
        };
        let alive = pid == std::process::id()
            || (Path::new("/proc/self").exists() && Path::new(&format!("/proc/{pid}")).exists());
        if !alive && entry.file_type().is_ok_and(|t| t.is_file()) {
            std::fs::remove_file(entry.path())?;
            removed += 1;
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stale_temporaries_of_dead_writers_are_swept_and_live_ones_kept() {
        let dir = std::env::temp_dir().join(format!("deltavla-sweep-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // No process has pid 4294967295 (above Linux's pid_max); ours is running.
        let dead = dir.join(".a.png.4294967295.tmp");
        let ours = dir.join(format!(".b.png.{}.tmp", std::process::id()));
        let other = dir.join("c.png");
        for path in [&dead, &ours, &other] {
            std::fs::write(path, b"x").unwrap();
        }
        assert_eq!(sweep_stale_temporaries(&dir).unwrap(), 1);
        assert!(!dead.exists() && ours.exists() && other.exists());
        assert_eq!(sweep_stale_temporaries(&dir.join("missing")).unwrap(), 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn writes_replace_and_leave_no_temporaries() {
        let dir = std::env::temp_dir().join(format!("deltavla-atomic-{}", std::process::id()));
        let path = dir.join("a.bin");
        write_atomic(&path, b"one").unwrap();
        write_atomic(&path, b"two").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"two");
        let leftovers: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .collect();
        assert!(leftovers.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_failed_write_leaves_the_old_file() {
        let dir = std::env::temp_dir().join(format!("deltavla-atomic-fail-{}", std::process::id()));
        let path = dir.join("a.bin");
        write_atomic(&path, b"old").unwrap();
        // A directory in the way of the rename makes the write fail after the temporary was written.
        let blocked = dir.join("blocked");
        std::fs::create_dir_all(blocked.join("inside")).unwrap();
        assert!(write_atomic(&blocked, b"new").is_err());
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let leftovers = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().ends_with(".tmp"))
            .count();
        assert_eq!(leftovers, 0);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
