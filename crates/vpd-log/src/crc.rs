//! Chunk CRCs on indexed reads. The mcap crate's `IndexedReader` decompresses each chunk it is
//! given without checking the chunk's `uncompressed_crc` (its `LinearReader`, which `vpd info`
//! uses, can). So the indexed reader gets vpd's own zstd and lz4 decompressors: the same
//! streaming decoders as the mcap crate's built-in ones, which also hash what they write; the
//! hash is compared with the chunk's CRC when the chunk is done. The chunk is decompressed once,
//! and CRC-32 (crc32fast, SIMD) costs a small fraction of the decompression.

use mcap::sans_io::decompressor::{DecompressResult, Decompressor};
use mcap::sans_io::IndexedReader;
use mcap::{McapError, McapResult};
use std::sync::{Arc, Mutex, PoisonError};

/// What the current chunk should hash to, and what it did.
#[derive(Default)]
struct State {
    /// The chunk's recorded CRC (0: none recorded, nothing to check).
    expected: u32,
    /// Bytes the chunk declares once decompressed; the hash is compared only over a complete
    /// chunk (a short one is the decompressor's error, reported by the mcap crate).
    expected_len: u64,
    written: u64,
    hasher: crc32fast::Hasher,
    /// The CRC computed for a chunk that did not match.
    mismatch: Option<u32>,
}

/// The CRC check shared by one indexed read's decompressors.
#[derive(Clone, Default)]
pub(crate) struct ChunkCrc(Arc<Mutex<State>>);

impl ChunkCrc {
    fn state(&self) -> std::sync::MutexGuard<'_, State> {
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Replaces the reader's zstd and lz4 decompressors with hashing ones.
    pub(crate) fn register(&self, reader: &mut IndexedReader) -> McapResult<()> {
        reader.add_decompressor(Hashing {
            inner: zstd_dec::ZstdDecoder::default(),
            crc: self.clone(),
        })?;
        reader.add_decompressor(Hashing {
            inner: lz4_dec::Lz4Decoder::new(),
            crc: self.clone(),
        })
    }

    /// The next chunk inserted should hash to `crc` over `len` bytes.
    pub(crate) fn expect(&self, crc: u32, len: u64) {
        let mut s = self.state();
        s.expected = crc;
        s.expected_len = len;
        s.written = 0;
        s.hasher = crc32fast::Hasher::new();
        s.mismatch = None;
    }

    /// The CRC the last chunk hashed to, when it differed from the recorded one.
    pub(crate) fn mismatch(&self) -> Option<u32> {
        self.state().mismatch
    }
}

struct Hashing<D> {
    inner: D,
    crc: ChunkCrc,
}

impl<D: Decompressor> Decompressor for Hashing<D> {
    fn next_read_size(&self) -> usize {
        self.inner.next_read_size()
    }

    fn decompress(&mut self, src: &[u8], dst: &mut [u8]) -> McapResult<DecompressResult> {
        let r = self.inner.decompress(src, dst)?;
        let mut s = self.crc.state();
        s.hasher.update(&dst[..r.wrote.min(dst.len())]);
        s.written += r.wrote as u64;
        Ok(r)
    }

    fn reset(&mut self) -> McapResult<()> {
        self.inner.reset()?;
        let mut s = self.crc.state();
        let got = std::mem::take(&mut s.hasher).finalize();
        if s.expected != 0 && s.written == s.expected_len && got != s.expected {
            s.mismatch = Some(got);
            return Err(McapError::DecompressionError(format!(
                "chunk CRC mismatch: decompressed data hashes to {got:#010x}, the chunk records {:#010x}",
                s.expected
            )));
        }
        Ok(())
    }

    fn name(&self) -> &'static str {
        self.inner.name()
    }
}

/// The mcap crate's built-in zstd decoder (mcap 0.26, src/sans_io/zstd.rs, MIT), which it does
/// not export.
mod zstd_dec {
    use super::*;
    use zstd::zstd_safe::{get_error_name, DStream, InBuffer, OutBuffer, ResetDirective, SafeResult};

    #[derive(Default)]
    pub struct ZstdDecoder {
        stream: Option<DStream<'static>>,
        need: usize,
    }

    fn handle_error(res: SafeResult) -> McapResult<usize> {
        res.map_err(|code| McapError::DecompressionError(get_error_name(code).into()))
    }

    impl Decompressor for ZstdDecoder {
        fn next_read_size(&self) -> usize {
            self.need
        }

        fn decompress(&mut self, src: &[u8], dst: &mut [u8]) -> McapResult<DecompressResult> {
            if self.stream.is_none() {
                let mut s = DStream::create();
                handle_error(s.init())?;
                self.stream = Some(s);
            }
            let stream = self.stream.as_mut().expect("stream created above");
            let mut input = InBuffer::around(src);
            let mut output = OutBuffer::around(dst);
            self.need = handle_error(stream.decompress_stream(&mut output, &mut input))?;
            Ok(DecompressResult {
                consumed: input.pos,
                wrote: output.pos(),
            })
        }

        fn reset(&mut self) -> McapResult<()> {
            self.need = 0;
            if let Some(s) = self.stream.as_mut() {
                handle_error(s.reset(ResetDirective::SessionOnly))?;
            }
            Ok(())
        }

        fn name(&self) -> &'static str {
            "zstd"
        }
    }
}

/// The mcap crate's built-in lz4 frame decoder (mcap 0.26, src/sans_io/lz4.rs, MIT), which it
/// does not export.
mod lz4_dec {
    use super::*;
    use lz4::liblz4::{
        check_error, LZ4FDecompressionContext, LZ4F_createDecompressionContext, LZ4F_decompress,
        LZ4F_freeDecompressionContext, LZ4F_resetDecompressionContext, LZ4F_VERSION,
    };
    use std::ptr;

    /// The smallest lz4 frame: the read hint before the first call and after each reset.
    const MIN_FRAME_SIZE: usize = 13;

    pub struct Lz4Decoder {
        /// Null until the first decompress call.
        context: LZ4FDecompressionContext,
        next_read_size: usize,
    }

    impl Lz4Decoder {
        pub fn new() -> Self {
            Lz4Decoder {
                context: LZ4FDecompressionContext(ptr::null_mut()),
                next_read_size: MIN_FRAME_SIZE,
            }
        }
    }

    impl Drop for Lz4Decoder {
        fn drop(&mut self) {
            if !self.context.0.is_null() {
                // SAFETY: created by LZ4F_createDecompressionContext and freed once, here.
                unsafe { LZ4F_freeDecompressionContext(self.context) };
            }
        }
    }

    fn lz4_err(e: std::io::Error) -> McapError {
        McapError::DecompressionError(format!("lz4: {e}"))
    }

    impl Decompressor for Lz4Decoder {
        fn next_read_size(&self) -> usize {
            self.next_read_size
        }

        fn decompress(&mut self, src: &[u8], dst: &mut [u8]) -> McapResult<DecompressResult> {
            if self.context.0.is_null() {
                let mut c = LZ4FDecompressionContext(ptr::null_mut());
                // SAFETY: `c` is a valid out-pointer for the new context.
                check_error(unsafe { LZ4F_createDecompressionContext(&mut c, LZ4F_VERSION) })
                    .map_err(lz4_err)?;
                self.context = c;
            }
            let mut dst_size = dst.len();
            let mut src_size = src.len();
            // SAFETY: the pointers and sizes describe `dst` and `src` exactly; liblz4 writes at
            // most `dst_size` bytes and reads at most `src_size`, and reports both back.
            let need = check_error(unsafe {
                LZ4F_decompress(
                    self.context,
                    dst.as_mut_ptr(),
                    &mut dst_size,
                    src.as_ptr(),
                    &mut src_size,
                    ptr::null(),
                )
            })
            .map_err(lz4_err)?;
            self.next_read_size = need;
            Ok(DecompressResult {
                consumed: src_size,
                wrote: dst_size,
            })
        }

        fn reset(&mut self) -> McapResult<()> {
            self.next_read_size = MIN_FRAME_SIZE;
            if !self.context.0.is_null() {
                // SAFETY: a live context owned by this decoder.
                unsafe { LZ4F_resetDecompressionContext(self.context) };
            }
            Ok(())
        }

        fn name(&self) -> &'static str {
            "lz4"
        }
    }
}
