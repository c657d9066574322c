//! The recording's file, written around the page cache (`O_DIRECT`) where the
//! file system allows it.
//!
//! Why: through the page cache the kernel copies every byte into freshly
//! allocated cache pages, which was 40 % of the logger's CPU time with
//! uncompressed chunks, and that time is taken from a core a spinning loop
//! needs. With `O_DIRECT` the disk reads the logger's own buffer.
//!
//! `O_DIRECT` writes whole aligned blocks at aligned offsets. `RecordingFile`
//! keeps an aligned buffer and writes it out when a write finds it full.
//! `flush` also writes the partial last block, padded with zeros, and keeps
//! that block in the buffer: the next write-out rewrites it with the bytes
//! that follow. The file is cut to its real length when it is finished (or
//! dropped). A killed logger therefore leaves everything up to the last flush,
//! then at most one block's worth of zeros, which readers see as a file cut
//! short.
//!
//! The MCAP writer streams a chunk straight into the file and then seeks back
//! to fill in the chunk's header (length, CRC): that saves copying every
//! chunk once more through a buffer of its own. A seek may go anywhere up to
//! the end. Bytes still in the buffer are overwritten there; bytes already
//! written out are patched on disk (read, change, rewrite each block), which
//! only happens when a chunk outgrows the buffer.
//!
//! Where `O_DIRECT` is refused (some file systems), the same code writes
//! through the page cache.

use std::fs::{File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::os::unix::fs::{FileExt, OpenOptionsExt};
use std::path::Path;

/// Alignment of `O_DIRECT` offsets, lengths and buffers: the largest logical
/// block size in use on Linux.
pub const BLOCK: usize = 4096;
/// Bytes written out at once: room for a whole MCAP chunk (about 1 MiB, see
/// `recorder::CHUNK_BYTES`) and its message index, so that filling in the
/// chunk's header finds it still in memory.
pub const BUFFER_BYTES: usize = 2 << 20;

#[derive(Clone, Copy)]
#[repr(C, align(4096))]
struct Block([u8; BLOCK]);

fn as_bytes(blocks: &mut [Block]) -> &mut [u8] {
    // SAFETY: `Block` is `repr(C)` around a byte array, so the slice is
    // `blocks.len() * BLOCK` contiguous, initialised bytes, borrowed mutably
    // for as long as `blocks` is.
    unsafe {
        std::slice::from_raw_parts_mut(blocks.as_mut_ptr().cast::<u8>(), blocks.len() * BLOCK)
    }
}

pub struct RecordingFile {
    file: File,
    blocks: Box<[Block]>,
    /// Bytes in the buffer.
    len: usize,
    /// File offset of the buffer's first byte (a multiple of `BLOCK`).
    base: u64,
    /// File offset of the next write, at most `base + len`.
    cursor: u64,
    direct: bool,
    /// `finish` ran: dropping has nothing left to do.
    finished: bool,
}

impl RecordingFile {
    /// Creates (truncates) `path`, with `O_DIRECT` when `direct` and the file
    /// system takes it.
    pub fn create(path: &Path, direct: bool) -> io::Result<RecordingFile> {
        let open = |flags: i32| {
            OpenOptions::new()
                // Read too: a patch reads back the blocks it changes.
                .read(true)
                .write(true)
                .create(true)
                .truncate(true)
                .custom_flags(flags)
                .open(path)
        };
        let (file, direct) = match direct {
            true => match open(libc::O_DIRECT) {
                Ok(f) => (f, true),
                Err(e) if e.raw_os_error() == Some(libc::EINVAL) => (open(0)?, false),
                Err(e) => return Err(e),
            },
            false => (open(0)?, false),
        };
        Ok(RecordingFile {
            file,
            blocks: vec![Block([0; BLOCK]); BUFFER_BYTES / BLOCK].into_boxed_slice(),
            len: 0,
            base: 0,
            cursor: 0,
            direct,
            finished: false,
        })
    }

    /// Whether writes bypass the page cache.
    pub fn is_direct(&self) -> bool {
        self.direct
    }

    /// Writes the buffer up to `len` rounded up to whole blocks, then keeps
    /// only the partial last block (if any) at the buffer's start.
    fn write_out(&mut self) -> io::Result<()> {
        if self.len == 0 {
            return Ok(());
        }
        let len = self.len;
        let padded = len.div_ceil(BLOCK) * BLOCK;
        let buf = as_bytes(&mut self.blocks);
        buf[len..padded].fill(0);
        self.file.write_all_at(&buf[..padded], self.base)?;
        let whole = len / BLOCK * BLOCK;
        buf.copy_within(whole..len, 0);
        self.base += whole as u64;
        self.len -= whole;
        Ok(())
    }

    /// Writes what is buffered and cuts the file to the bytes written.
    pub fn finish(&mut self) -> io::Result<()> {
        self.write_out()?;
        self.file.set_len(self.end())?;
        self.finished = true;
        Ok(())
    }

    fn end(&self) -> u64 {
        self.base + self.len as u64
    }

    /// Overwrites bytes that are already in the file (before `base`, so in
    /// whole blocks there): each block is read, changed and written back.
    fn patch(&mut self, at: u64, data: &[u8]) -> io::Result<()> {
        let mut block = Block([0; BLOCK]);
        let mut done = 0;
        while done < data.len() {
            let pos = at + done as u64;
            let start = pos / BLOCK as u64 * BLOCK as u64;
            let from = (pos - start) as usize;
            let n = (BLOCK - from).min(data.len() - done);
            self.file.read_exact_at(&mut block.0, start)?;
            block.0[from..from + n].copy_from_slice(&data[done..done + n]);
            self.file.write_all_at(&block.0, start)?;
            done += n;
        }
        Ok(())
    }
}

impl Write for RecordingFile {
    fn write(&mut self, data: &[u8]) -> io::Result<usize> {
        self.finished = false;
        if data.is_empty() {
            return Ok(0);
        }
        if self.cursor < self.base {
            let n = data.len().min((self.base - self.cursor) as usize);
            self.patch(self.cursor, &data[..n])?;
            self.cursor += n as u64;
            return Ok(n);
        }
        if self.cursor - self.base == BUFFER_BYTES as u64 {
            // Full, and the cursor at its end: make room.
            self.write_out()?;
        }
        let at = (self.cursor - self.base) as usize;
        let n = data.len().min(BUFFER_BYTES - at);
        as_bytes(&mut self.blocks)[at..at + n].copy_from_slice(&data[..n]);
        self.cursor += n as u64;
        self.len = self.len.max(at + n);
        Ok(n)
    }

    /// Everything written so far reaches the file (see the module comment).
    fn flush(&mut self) -> io::Result<()> {
        self.write_out()
    }
}

/// Anywhere from the start to the end, not beyond: the MCAP writer only goes
/// back to fill in a chunk's header, then to the end again.
impl Seek for RecordingFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        let end = self.end();
        let target = match pos {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::End(d) => end.checked_add_signed(d),
            SeekFrom::Current(d) => self.cursor.checked_add_signed(d),
        };
        match target {
            Some(p) if p <= end => {
                self.cursor = p;
                Ok(p)
            }
            _ => Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "seek beyond the end of the recording file",
            )),
        }
    }

    fn stream_position(&mut self) -> io::Result<u64> {
        Ok(self.cursor)
    }
}

impl Drop for RecordingFile {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.finish();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A file path of this test alone, removed when dropped.
    struct Scratch(std::path::PathBuf);

    impl Scratch {
        fn new(test: &str) -> Scratch {
            let dir = std::env::temp_dir()
                .join(format!("cell-logger-direct-{}-{test}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            Scratch(dir)
        }
        fn file(&self) -> std::path::PathBuf {
            self.0.join("r.mcap")
        }
    }

    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }

    fn bytes(n: usize, seed: u8) -> Vec<u8> {
        (0..n)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect()
    }

    fn pieces() -> Vec<Vec<u8>> {
        // Sizes around the block and buffer edges, flushes in between.
        [
            1,
            4095,
            4097,
            10_000,
            BUFFER_BYTES - 3,
            7,
            BUFFER_BYTES + 5,
            300,
        ]
        .iter()
        .enumerate()
        .map(|(i, &n)| bytes(n, i as u8))
        .collect()
    }

    fn check(direct: bool) {
        let dir = Scratch::new(if direct { "direct" } else { "buffered" });
        let path = dir.file();
        let mut f = RecordingFile::create(&path, direct).unwrap();
        let mut want = Vec::new();
        for (i, p) in pieces().iter().enumerate() {
            f.write_all(p).unwrap();
            want.extend_from_slice(p);
            assert_eq!(f.stream_position().unwrap(), want.len() as u64);
            if i % 2 == 1 {
                f.flush().unwrap();
                // Flushed: the file holds every byte so far, then zeros to the block.
                let on_disk = std::fs::read(&path).unwrap();
                assert_eq!(&on_disk[..want.len()], &want[..]);
                assert_eq!(on_disk.len(), want.len().div_ceil(BLOCK) * BLOCK);
                assert!(on_disk[want.len()..].iter().all(|&b| b == 0));
            }
        }
        f.finish().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), want);
    }

    #[test]
    fn writes_come_back_exactly_with_and_without_o_direct() {
        let dir = Scratch::new("probe");
        assert!(
            RecordingFile::create(&dir.file(), true)
                .unwrap()
                .is_direct(),
            "the test needs a file system that takes O_DIRECT (temp dir: {})",
            std::env::temp_dir().display()
        );
        check(true);
        check(false);
    }

    #[test]
    fn a_dropped_file_has_its_exact_length() {
        let dir = Scratch::new("dropped");
        let path = dir.file();
        let data = bytes(5000, 9);
        {
            let mut f = RecordingFile::create(&path, true).unwrap();
            f.write_all(&data).unwrap();
        }
        assert_eq!(std::fs::read(&path).unwrap(), data);
    }

    /// Writes `data`, then overwrites `patches` (offset, bytes) after seeking
    /// back, with flushes in between, and checks every byte of the result.
    fn patched(direct: bool, data: &[u8], patches: &[(u64, Vec<u8>)]) {
        let dir = Scratch::new(&format!("patch-{direct}-{}-{}", data.len(), patches.len()));
        let path = dir.file();
        let mut f = RecordingFile::create(&path, direct).unwrap();
        let mut want = data.to_vec();
        f.write_all(data).unwrap();
        for (i, (at, bytes)) in patches.iter().enumerate() {
            if i % 2 == 0 {
                f.flush().unwrap();
            }
            assert_eq!(f.seek(SeekFrom::Start(*at)).unwrap(), *at);
            f.write_all(bytes).unwrap();
            assert_eq!(f.stream_position().unwrap(), at + bytes.len() as u64);
            let at = *at as usize;
            want[at..at + bytes.len()].copy_from_slice(bytes);
            assert_eq!(f.seek(SeekFrom::End(0)).unwrap(), data.len() as u64);
        }
        let tail = bytes(777, 42);
        f.write_all(&tail).unwrap();
        want.extend_from_slice(&tail);
        f.finish().unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), want);
    }

    #[test]
    fn seeking_back_overwrites_in_the_buffer_and_on_disk() {
        // Two and a half buffers: the first bytes are on disk long before the
        // end, the last ones still in the buffer; patches straddle blocks and
        // the buffer's start.
        let n = BUFFER_BYTES * 5 / 2;
        let data = bytes(n, 3);
        let patches = vec![
            (10, bytes(40, 1)),
            (BLOCK as u64 - 5, bytes(20, 2)),
            (BUFFER_BYTES as u64 - 100, bytes(9000, 4)),
            (n as u64 - 50, bytes(50, 5)),
            (0, bytes(3 * BLOCK + 1, 6)),
        ];
        patched(true, &data, &patches);
        patched(false, &data, &patches);
        // All within one buffer, as when the MCAP writer fills in a chunk header.
        patched(true, &bytes(5000, 7), &[(17, bytes(60, 8))]);
    }

    #[test]
    fn seeks_go_up_to_the_end_and_not_beyond() {
        let dir = Scratch::new("seek");
        let mut f = RecordingFile::create(&dir.file(), true).unwrap();
        f.write_all(&bytes(100, 1)).unwrap();
        assert_eq!(f.seek(SeekFrom::End(0)).unwrap(), 100);
        assert_eq!(f.seek(SeekFrom::Start(10)).unwrap(), 10);
        assert_eq!(f.seek(SeekFrom::Current(5)).unwrap(), 15);
        let e = f.seek(SeekFrom::Start(101)).unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::InvalidInput);
        assert!(f.seek(SeekFrom::End(1)).is_err());
        assert!(f.seek(SeekFrom::Current(-200)).is_err());
        assert_eq!(
            f.stream_position().unwrap(),
            15,
            "a refused seek moves nothing"
        );
    }
}
