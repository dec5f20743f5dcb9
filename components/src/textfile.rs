//! Reading the small text files a user hands over (configuration, scenario, manifest, trajectories) so that
//! a wrong path cannot hang or exhaust the process: only regular files are read (a FIFO would block, a
//! device such as `/dev/zero` never ends), and never more than a stated size.

use std::io::Read;
use std::path::Path;

/// Largest configuration or scenario file read: such files are a few kilobytes; 16 MiB leaves room for
/// generated ones while bounding what a mistaken path can cost.
pub const MAX_SETTINGS_BYTES: u64 = 16 << 20;

/// Largest data document read whole (a scene's ground truth, a scene graph): far above what a room holds
/// (a 100 000-node graph is about 30 MB), low enough that a wrong path cannot exhaust memory.
pub const MAX_DOCUMENT_BYTES: u64 = 1 << 30;

/// The whole text of the regular file at `path` (symbolic links followed), refusing anything else and any
/// file over `max_bytes`. Errors read as the reason alone ("is a FIFO, not a regular file"), for the caller
/// to prefix with the path.
pub fn read_text_file(path: &Path, max_bytes: u64) -> std::io::Result<String> {
    let meta = std::fs::metadata(path)?;
    if !meta.is_file() {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is {}, not a regular file", kind_of(&meta)),
        ));
    }
    if meta.len() > max_bytes {
        return Err(too_large(meta.len(), max_bytes));
    }
    let file = std::fs::File::open(path)?;
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    // The file may grow between the check and the read; `take` keeps the bound anyway.
    file.take(max_bytes + 1).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > max_bytes {
        return Err(too_large(bytes.len() as u64, max_bytes));
    }
    String::from_utf8(bytes).map_err(|e| {
        std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("is not UTF-8 text (byte {})", e.utf8_error().valid_up_to()),
        )
    })
}

fn too_large(found: u64, max: u64) -> std::io::Error {
    std::io::Error::new(
        std::io::ErrorKind::InvalidInput,
        format!("is {found} bytes, more than the {max} bytes read from such a file"),
    )
}

fn kind_of(meta: &std::fs::Metadata) -> &'static str {
    if meta.is_dir() {
        return "a directory";
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        let t = meta.file_type();
        if t.is_fifo() {
            return "a FIFO";
        }
        if t.is_char_device() {
            return "a character device";
        }
        if t.is_block_device() {
            return "a block device";
        }
        if t.is_socket() {
            return "a socket";
        }
    }
    "not a regular file"
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_devices_directories_and_large_files() {
        let e = read_text_file(Path::new("/dev/zero"), MAX_SETTINGS_BYTES).unwrap_err().to_string();
        assert!(e.contains("character device"), "{e}");
        let dir = std::env::temp_dir();
        let e = read_text_file(&dir, MAX_SETTINGS_BYTES).unwrap_err().to_string();
        assert!(e.contains("directory"), "{e}");
        let file = dir.join(format!("dgsg-textfile-{}.txt", std::process::id()));
        std::fs::write(&file, "0123456789").unwrap();
        assert_eq!(read_text_file(&file, 10).unwrap(), "0123456789");
        let e = read_text_file(&file, 9).unwrap_err().to_string();
        assert!(e.contains("10 bytes"), "{e}");
        std::fs::remove_file(&file).unwrap();
    }
}
