//! Reading a user-named file whole, with a bound: `/dev/zero` or a multi-gigabyte file named
//! as a config must be an error that names the file, not a visit from the kernel's OOM killer.

use std::io::{self, Read};
use std::path::Path;

/// Configs, scenarios, run summaries: far above any real one.
pub const MAX_TEXT_FILE_BYTES: u64 = 16 << 20;

/// Latency interval logs, frame tables, images: an hour-long run's are well below this.
pub const MAX_DATA_FILE_BYTES: u64 = 256 << 20;

/// Reads `path` whole when it holds at most `max_bytes`; a longer file (or an endless device)
/// is refused after `max_bytes + 1` bytes, with an `InvalidData` error saying so.
pub fn read_bounded(path: &Path, max_bytes: u64) -> io::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)?.take(max_bytes.saturating_add(1)).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(io::Error::new(
            io::ErrorKind::InvalidData,
            format!("more than {} MiB, the limit for this kind of file", max_bytes >> 20),
        ));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_endless_device_is_refused_and_a_small_file_read() {
        let err = read_bounded(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidData);
        assert!(err.to_string().contains("more than 1 MiB"), "{err}");
        let dir = std::env::temp_dir().join(format!("file-input-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("small.toml");
        std::fs::write(&path, b"x = 1\n").unwrap();
        assert_eq!(read_bounded(&path, 6).unwrap(), b"x = 1\n");
        assert!(read_bounded(&path, 5).is_err(), "one byte over the bound");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
