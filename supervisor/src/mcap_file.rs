//! `run.mcap`'s writer: an indexed, chunked MCAP file (<https://mcap.dev/spec>) whose chunks
//! are built in memory and compressed with LZ4 in one call each.
//!
//! Written here, not taken from the `mcap` crate's `Writer`, for what that writer costs: of a
//! PD–PD run's supervisor (1.81 G instructions for the 20 s helix, callgrind), 58 % went through
//! `Writer::write_to_known_channel` and only 13 points of it were LZ4 compressing. The rest was
//! the way a record reaches the compressor: field by field (`binrw`), each write a streaming
//! LZ4 call (`LZ4F_compressUpdate`, with a content checksum besides the chunk's CRC) behind a
//! CRC update, for 190 000 messages of about 80 bytes. Here a message is one append to the
//! open chunk's buffer and one index entry; a full chunk is CRC-checked and compressed whole.
//! The crate still reads what this writes back, CRCs checked, in the tests below; the end-to-end
//! tests read the runs' files with Python's `mcap` reader.
//!
//! What the file holds, in order: the header; metadata records; chunks (the schemas and
//! channels, each where it is first used, and the messages), each followed by one message
//! index per channel it holds; the data end with the data section's CRC; the summary (schemas,
//! channels, statistics, metadata indexes, chunk indexes) and its offsets; the footer with the
//! summary's CRC. A chunk goes to the output whole, once it is full (or flushed), so a file cut
//! short (a full disk, a killed supervisor) is readable up to its last whole chunk.

use std::collections::BTreeMap;
use std::io::{self, Write};

/// The file's magic, at its start and end.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Record opcodes (MCAP spec, "Records").
mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// The chunks' compression, as the chunk records name it. LZ4, not zstd (the Foxglove SDK's
/// default): on the 20 s helix the file is 1.2× larger (12.3 MB against 10.1 MB, both written
/// by the `mcap` crate) and the recorder spent a tenth less CPU, on a core it shares with a rig
/// process in realtime.
const COMPRESSION: &str = "lz4";

/// Little-endian serialisation of MCAP's field types into a byte buffer.
trait Put {
    fn u8(&mut self, v: u8);
    fn u16(&mut self, v: u16);
    fn u32(&mut self, v: u32);
    fn u64(&mut self, v: u64);
    /// A `String` or `Bytes` field: its length as a `uint32`, then its bytes.
    fn bytes(&mut self, v: &[u8]);
    /// A record: its opcode, its length as a `uint64`, then what `body` writes.
    fn record(&mut self, opcode: u8, body: impl FnOnce(&mut Self));
    /// A `Map` or `Array` field: its length in bytes as a `uint32`, then what `body` writes.
    fn sized(&mut self, body: impl FnOnce(&mut Self));
}

impl Put for Vec<u8> {
    fn u8(&mut self, v: u8) {
        self.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.extend_from_slice(&v.to_le_bytes());
    }
    fn bytes(&mut self, v: &[u8]) {
        self.u32(v.len() as u32);
        self.extend_from_slice(v);
    }
    fn record(&mut self, opcode: u8, body: impl FnOnce(&mut Self)) {
        self.push(opcode);
        let at = self.len();
        self.u64(0);
        body(self);
        let len = (self.len() - at - 8) as u64;
        self[at..at + 8].copy_from_slice(&len.to_le_bytes());
    }
    fn sized(&mut self, body: impl FnOnce(&mut Self)) {
        let at = self.len();
        self.u32(0);
        body(self);
        let len = (self.len() - at - 4) as u32;
        self[at..at + 4].copy_from_slice(&len.to_le_bytes());
    }
}

/// The output, with its position and the CRC of everything written to it.
struct Out<W> {
    w: W,
    position: u64,
    crc: crc32fast::Hasher,
}

impl<W: Write> Out<W> {
    fn put(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.w.write_all(bytes)?;
        self.position += bytes.len() as u64;
        self.crc.update(bytes);
        Ok(())
    }
}

/// A schema as the summary repeats it.
struct Schema {
    name: String,
    encoding: String,
    data: Vec<u8>,
}

/// A channel as the summary repeats it, with its messages so far and those in the open chunk.
struct Channel {
    schema_id: u16,
    topic: String,
    message_encoding: String,
    /// Messages written on it.
    count: u64,
    /// The open chunk's messages on it: log time, offset in the chunk's records.
    in_chunk: Vec<(u64, u64)>,
}

/// One written chunk, for its chunk index.
struct ChunkIndex {
    bounds: (u64, u64),
    start: u64,
    length: u64,
    message_indexes: Vec<(u16, u64)>,
    message_index_length: u64,
    compressed_size: u64,
    uncompressed_size: u64,
}

/// An MCAP file being written to `W` (see the module's docs). Errors are the output's:
/// after one, the file is whole up to the last chunk written before it.
pub struct McapFile<W: Write> {
    out: Out<W>,
    /// Target uncompressed size of a chunk \[bytes\]: a chunk is written once it holds more.
    chunk_bytes: usize,
    /// The open chunk's records, uncompressed.
    chunk: Vec<u8>,
    /// The earliest and latest log time of the open chunk's messages.
    chunk_bounds: Option<(u64, u64)>,
    /// Compressed chunk and record scratch, reused.
    compressed: Vec<u8>,
    scratch: Vec<u8>,
    schemas: Vec<Schema>,
    /// By id.
    channels: Vec<Channel>,
    bounds: Option<(u64, u64)>,
    chunks: Vec<ChunkIndex>,
    /// Metadata records: offset, length, name.
    metadata: Vec<(u64, u64, String)>,
    finished: bool,
}

impl<W: Write> std::fmt::Debug for McapFile<W> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapFile")
            .field("position", &self.out.position)
            .field("chunks", &self.chunks.len())
            .field("channels", &self.channels.len())
            .finish_non_exhaustive()
    }
}

impl<W: Write> McapFile<W> {
    /// Starts a file on `w`: magic and header (profile none, `library`). Chunks hold about
    /// `chunk_bytes` of records each, uncompressed.
    pub fn new(w: W, library: &str, chunk_bytes: usize) -> io::Result<Self> {
        let mut file = Self {
            out: Out {
                w,
                position: 0,
                crc: crc32fast::Hasher::new(),
            },
            chunk_bytes,
            chunk: Vec::with_capacity(chunk_bytes + 64 * 1024),
            chunk_bounds: None,
            compressed: Vec::new(),
            scratch: Vec::new(),
            schemas: Vec::new(),
            channels: Vec::new(),
            bounds: None,
            chunks: Vec::new(),
            metadata: Vec::new(),
            finished: false,
        };
        let mut head = MAGIC.to_vec();
        head.record(op::HEADER, |r| {
            r.bytes(b"");
            r.bytes(library.as_bytes());
        });
        file.out.put(&head)?;
        Ok(file)
    }

    /// The id of a schema (an existing one if all three are equal), its record written into
    /// the open chunk when new. Ids start at 1 (0 is a channel without a schema).
    pub fn add_schema(&mut self, name: &str, encoding: &str, data: &[u8]) -> io::Result<u16> {
        let known = self
            .schemas
            .iter()
            .position(|s| s.name == name && s.encoding == encoding && s.data == data);
        if let Some(i) = known {
            return Ok(i as u16 + 1);
        }
        let id = u16::try_from(self.schemas.len() + 1)
            .map_err(|_| io::Error::other("more than 65 535 schemas"))?;
        let schema = Schema {
            name: name.to_owned(),
            encoding: encoding.to_owned(),
            data: data.to_vec(),
        };
        schema_record(&mut self.chunk, id, &schema);
        self.schemas.push(schema);
        Ok(id)
    }

    /// A new channel's id (from 0, in order), its record written into the open chunk.
    pub fn add_channel(
        &mut self,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
    ) -> io::Result<u16> {
        let id = u16::try_from(self.channels.len())
            .map_err(|_| io::Error::other("more than 65 536 channels"))?;
        if usize::from(schema_id) > self.schemas.len() {
            return Err(io::Error::other(format!(
                "channel `{topic}`: no schema {schema_id}"
            )));
        }
        let channel = Channel {
            schema_id,
            topic: topic.to_owned(),
            message_encoding: message_encoding.to_owned(),
            count: 0,
            in_chunk: Vec::new(),
        };
        channel_record(&mut self.chunk, id, &channel);
        self.channels.push(channel);
        Ok(id)
    }

    /// A message on `channel` (an id from [`Self::add_channel`]) into the open chunk, which is
    /// written once full. After [`Self::finish`], an error.
    pub fn write(
        &mut self,
        channel: u16,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> io::Result<()> {
        if self.finished {
            return Err(io::Error::other("a message after the file was finished"));
        }
        let Some(c) = self.channels.get_mut(usize::from(channel)) else {
            return Err(io::Error::other(format!(
                "message on unknown channel {channel}"
            )));
        };
        c.in_chunk.push((log_time, self.chunk.len() as u64));
        c.count += 1;
        widen(&mut self.chunk_bounds, log_time);
        let r = &mut self.chunk;
        r.u8(op::MESSAGE);
        r.u64(2 + 4 + 8 + 8 + data.len() as u64);
        r.u16(channel);
        r.u32(sequence);
        r.u64(log_time);
        r.u64(publish_time);
        r.extend_from_slice(data);
        if self.chunk.len() >= self.chunk_bytes {
            self.end_chunk()?;
        }
        Ok(())
    }

    /// A metadata record (`name`, key–value pairs), after the open chunk, which it ends.
    pub fn metadata(&mut self, name: &str, entries: &BTreeMap<String, String>) -> io::Result<()> {
        self.end_chunk()?;
        let r = &mut self.scratch;
        r.clear();
        r.record(op::METADATA, |r| {
            r.bytes(name.as_bytes());
            r.sized(|r| {
                for (k, v) in entries {
                    r.bytes(k.as_bytes());
                    r.bytes(v.as_bytes());
                }
            });
        });
        self.metadata
            .push((self.out.position, r.len() as u64, name.to_owned()));
        self.out.put(&self.scratch)
    }

    /// Ends the open chunk and flushes the output: what was written so far is readable.
    pub fn flush(&mut self) -> io::Result<()> {
        self.end_chunk()?;
        self.out.w.flush()
    }

    /// Ends the data section and writes the summary, its offsets, the footer and the closing
    /// magic, then flushes the output. Later calls do nothing.
    pub fn finish(&mut self) -> io::Result<()> {
        if self.finished {
            return Ok(());
        }
        self.end_chunk()?;
        self.finished = true;
        let crc = self.out.crc.clone().finalize();
        let mut end = Vec::new();
        end.record(op::DATA_END, |r| r.u32(crc));
        self.out.put(&end)?;
        let summary_start = self.out.position;
        let mut s = Vec::new();
        let mut groups = Vec::new();
        let mut group = |s: &mut Vec<u8>, opcode: u8, body: &dyn Fn(&mut Vec<u8>)| {
            let start = s.len();
            body(s);
            if s.len() > start {
                groups.push((
                    opcode,
                    summary_start + start as u64,
                    (s.len() - start) as u64,
                ));
            }
        };
        group(&mut s, op::SCHEMA, &|s| {
            for (i, schema) in self.schemas.iter().enumerate() {
                schema_record(s, i as u16 + 1, schema);
            }
        });
        group(&mut s, op::CHANNEL, &|s| {
            for (i, channel) in self.channels.iter().enumerate() {
                channel_record(s, i as u16, channel);
            }
        });
        group(&mut s, op::STATISTICS, &|s| self.statistics(s));
        group(&mut s, op::METADATA_INDEX, &|s| {
            for (offset, length, name) in &self.metadata {
                s.record(op::METADATA_INDEX, |r| {
                    r.u64(*offset);
                    r.u64(*length);
                    r.bytes(name.as_bytes());
                });
            }
        });
        group(&mut s, op::CHUNK_INDEX, &|s| {
            for c in &self.chunks {
                chunk_index_record(s, c);
            }
        });
        let summary_offset_start = summary_start + s.len() as u64;
        for (opcode, start, length) in groups {
            s.record(op::SUMMARY_OFFSET, |r| {
                r.u8(opcode);
                r.u64(start);
                r.u64(length);
            });
        }
        s.u8(op::FOOTER);
        s.u64(8 + 8 + 4);
        s.u64(summary_start);
        s.u64(summary_offset_start);
        let summary_crc = crc32fast::hash(&s);
        s.u32(summary_crc);
        s.extend_from_slice(MAGIC);
        self.out.put(&s)?;
        self.out.w.flush()
    }

    /// The output, flushed or not as the last call left it.
    pub fn get_ref(&self) -> &W {
        &self.out.w
    }

    fn statistics(&self, s: &mut Vec<u8>) {
        let (start, end) = self.bounds.unwrap_or((0, 0));
        s.record(op::STATISTICS, |r| {
            r.u64(self.channels.iter().map(|c| c.count).sum());
            r.u16(self.schemas.len() as u16);
            r.u32(self.channels.len() as u32);
            r.u32(0); // attachments
            r.u32(self.metadata.len() as u32);
            r.u32(self.chunks.len() as u32);
            r.u64(start);
            r.u64(end);
            r.sized(|r| {
                for (id, c) in self.channels.iter().enumerate() {
                    if c.count > 0 {
                        r.u16(id as u16);
                        r.u64(c.count);
                    }
                }
            });
        });
    }

    /// Writes the open chunk, if it holds anything, and its message indexes.
    fn end_chunk(&mut self) -> io::Result<()> {
        if self.chunk.is_empty() {
            return Ok(());
        }
        // A chunk of schemas and channels only has no messages, and its bounds are zero.
        let bounds = match self.chunk_bounds.take() {
            Some((first, last)) => {
                widen(&mut self.bounds, first);
                widen(&mut self.bounds, last);
                (first, last)
            }
            None => (0, 0),
        };
        let crc = crc32fast::hash(&self.chunk);
        self.compressed.clear();
        let mut enc = lz4::EncoderBuilder::new()
            // The chunk's CRC covers the records: no checksum of LZ4's own (MCAP's writers
            // and readers do the same).
            .checksum(lz4::ContentChecksum::NoChecksum)
            .block_checksum(lz4::liblz4::BlockChecksum::NoBlockChecksum)
            // Independent blocks: a linked block keeps the last 64 KiB as the next one's
            // dictionary, a copy per block; independent ones took 28 % fewer instructions on
            // the helix's chunks, which came out 1.4 % smaller.
            .block_mode(lz4::BlockMode::Independent)
            .build(std::mem::take(&mut self.compressed))?;
        enc.write_all(&self.chunk)?;
        let (compressed, done) = enc.finish();
        self.compressed = compressed;
        done?;
        let start = self.out.position;
        let r = &mut self.scratch;
        r.clear();
        r.u8(op::CHUNK);
        let header = 8 + 8 + 8 + 4 + 4 + COMPRESSION.len() as u64 + 8;
        r.u64(header + self.compressed.len() as u64);
        r.u64(bounds.0);
        r.u64(bounds.1);
        r.u64(self.chunk.len() as u64);
        r.u32(crc);
        r.bytes(COMPRESSION.as_bytes());
        r.u64(self.compressed.len() as u64);
        self.out.put(&self.scratch)?;
        self.out.put(&self.compressed)?;
        let length = self.out.position - start;
        let mut message_indexes = Vec::new();
        let r = &mut self.scratch;
        r.clear();
        for (id, c) in self.channels.iter_mut().enumerate() {
            let entries = &mut c.in_chunk;
            if entries.is_empty() {
                continue;
            }
            message_indexes.push((id as u16, self.out.position + r.len() as u64));
            r.record(op::MESSAGE_INDEX, |r| {
                r.u16(id as u16);
                r.sized(|r| {
                    for &(t, offset) in entries.iter() {
                        r.u64(t);
                        r.u64(offset);
                    }
                });
            });
            entries.clear();
        }
        self.out.put(&self.scratch)?;
        self.chunks.push(ChunkIndex {
            bounds,
            start,
            length,
            message_indexes,
            message_index_length: self.scratch.len() as u64,
            compressed_size: self.compressed.len() as u64,
            uncompressed_size: self.chunk.len() as u64,
        });
        self.chunk.clear();
        Ok(())
    }
}

/// Widens `bounds` to hold `t`.
fn widen(bounds: &mut Option<(u64, u64)>, t: u64) {
    *bounds = Some(match *bounds {
        None => (t, t),
        Some((a, b)) => (a.min(t), b.max(t)),
    });
}

fn schema_record(r: &mut Vec<u8>, id: u16, s: &Schema) {
    r.record(op::SCHEMA, |r| {
        r.u16(id);
        r.bytes(s.name.as_bytes());
        r.bytes(s.encoding.as_bytes());
        r.bytes(&s.data);
    });
}

fn channel_record(r: &mut Vec<u8>, id: u16, c: &Channel) {
    r.record(op::CHANNEL, |r| {
        r.u16(id);
        r.u16(c.schema_id);
        r.bytes(c.topic.as_bytes());
        r.bytes(c.message_encoding.as_bytes());
        r.sized(|_| {}); // metadata: none
    });
}

fn chunk_index_record(r: &mut Vec<u8>, c: &ChunkIndex) {
    r.record(op::CHUNK_INDEX, |r| {
        r.u64(c.bounds.0);
        r.u64(c.bounds.1);
        r.u64(c.start);
        r.u64(c.length);
        r.sized(|r| {
            for &(id, offset) in &c.message_indexes {
                r.u16(id);
                r.u64(offset);
            }
        });
        r.u64(c.message_index_length);
        r.bytes(COMPRESSION.as_bytes());
        r.u64(c.compressed_size);
        r.u64(c.uncompressed_size);
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

    /// Every record of `bytes` through the `mcap` crate's linear reader with every CRC checked:
    /// the opcodes in order.
    fn records(bytes: &[u8]) -> mcap::McapResult<Vec<u8>> {
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_validate_chunk_crcs(true)
                .with_validate_data_section_crc(true)
                .with_validate_summary_section_crc(true),
        );
        let mut rest = bytes;
        let mut ops = Vec::new();
        while let Some(event) = reader.next_event() {
            match event? {
                LinearReadEvent::ReadRequest(n) => {
                    let n = n.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                }
                LinearReadEvent::Record { opcode, data } => {
                    mcap::parse_record(opcode, data)?;
                    ops.push(opcode);
                }
            }
        }
        Ok(ops)
    }

    /// A message as sent and read back: channel, sequence, log time, data.
    type Sent = (u16, u32, u64, Vec<u8>);

    /// A file of two channels on one schema and one without, with `n` messages in chunks of
    /// `chunk_bytes`, flushed halfway; each message's data names its channel and number.
    fn sample(n: u32, chunk_bytes: usize) -> (Vec<u8>, Vec<Sent>) {
        let mut f = McapFile::new(Vec::new(), "test", chunk_bytes).expect("in memory");
        let meta = BTreeMap::from([("name".to_owned(), "a run".to_owned())]);
        f.metadata("scenario", &meta).expect("in memory");
        let s = f.add_schema("pose", "protobuf", b"\x01\x02").expect("new");
        assert_eq!(f.add_schema("pose", "protobuf", b"\x01\x02").ok(), Some(s));
        let a = f.add_channel(s, "/a", "protobuf").expect("new");
        let b = f.add_channel(s, "/b", "protobuf").expect("new");
        let c = f.add_channel(0, "/log", "json").expect("new");
        let mut sent = Vec::new();
        for i in 0..n {
            let ch = [a, b, c][i as usize % 3];
            // Log times out of order across channels, as the timing batches arrive.
            let t = 1_000 * u64::from(i) + if ch == c { 0 } else { 500 };
            let data = format!("{ch}:{i}").into_bytes();
            f.write(ch, i, t, t + 1, &data).expect("in memory");
            sent.push((ch, i, t, data));
            if i == n / 2 {
                f.flush().expect("in memory");
            }
        }
        f.finish().expect("in memory");
        f.finish().expect("a second finish does nothing");
        (f.get_ref().clone(), sent)
    }

    #[test]
    fn the_mcap_crate_reads_back_every_message_with_every_crc_checked() {
        let (bytes, sent) = sample(1_000, 512);
        let ops = records(&bytes).expect("a valid file");
        assert_eq!(ops.first(), Some(&op::HEADER));
        assert_eq!(ops.last(), Some(&op::FOOTER));
        assert_eq!(
            ops.iter().filter(|&&o| o == op::MESSAGE).count(),
            sent.len()
        );
        let got: Vec<_> = mcap::MessageStream::new(&bytes)
            .expect("a valid file")
            .map(|m| {
                let m = m.expect("a valid message");
                let id = m.channel.id;
                (id, m.sequence, m.log_time, m.data.into_owned())
            })
            .collect();
        assert_eq!(got, sent);
    }

    #[test]
    fn the_summary_indexes_every_chunk_message_and_metadata_record() {
        let (bytes, sent) = sample(1_000, 512);
        let summary = mcap::Summary::read(&bytes)
            .expect("a valid summary")
            .expect("a summary");
        let stats = summary.stats.as_ref().expect("statistics");
        assert_eq!(stats.message_count, sent.len() as u64);
        assert_eq!(stats.channel_count, 3);
        assert_eq!(stats.schema_count, 1);
        assert_eq!(stats.metadata_count, 1);
        assert_eq!(stats.chunk_count as usize, summary.chunk_indexes.len());
        assert!(
            summary.chunk_indexes.len() > 10,
            "{}",
            summary.chunk_indexes.len()
        );
        assert_eq!(stats.message_start_time, 500);
        assert_eq!(stats.message_end_time, 999_500);
        assert_eq!(stats.channel_message_counts.values().sum::<u64>(), 1_000);
        assert_eq!(summary.channels[&2].topic, "/log");
        assert!(summary.channels[&2].schema.is_none());
        assert_eq!(summary.schemas[&1].name, "pose");
        // Every message found through its chunk's message index, at the time indexed.
        let mut found = Vec::new();
        for chunk in &summary.chunk_indexes {
            for (channel, entries) in summary
                .read_message_indexes(&bytes, chunk)
                .expect("message indexes")
            {
                for e in entries {
                    let m = summary.seek_message(&bytes, chunk, &e).expect("a message");
                    assert_eq!((m.channel.id, m.log_time), (channel.id, e.log_time));
                    assert!(
                        (chunk.message_start_time..=chunk.message_end_time).contains(&m.log_time)
                    );
                    found.push(m.sequence);
                }
            }
        }
        found.sort_unstable();
        assert_eq!(found, (0..1_000).collect::<Vec<_>>());
        let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).expect("metadata");
        assert_eq!(meta.name, "scenario");
        assert_eq!(meta.metadata["name"], "a run");
    }

    #[test]
    fn a_file_cut_short_keeps_every_chunk_written_before_the_cut() {
        let mut f = McapFile::new(Vec::new(), "test", 256).expect("in memory");
        let ch = f.add_channel(0, "/a", "json").expect("new");
        for i in 0..100 {
            f.write(ch, i, u64::from(i), u64::from(i), b"0123456789")
                .expect("in memory");
        }
        f.flush().expect("in memory");
        // What a killed supervisor leaves: every chunk so far, no summary.
        let cut = f.get_ref().clone();
        let read = mcap::MessageStream::new(&cut)
            .expect("a valid start")
            .take_while(Result::is_ok)
            .count();
        assert_eq!(read, 100);
    }

    #[test]
    fn a_message_on_an_unknown_channel_or_schema_or_after_the_end_is_an_error() {
        let mut f = McapFile::new(Vec::new(), "test", 256).expect("in memory");
        assert!(f.write(0, 0, 0, 0, b"").is_err());
        assert!(f.add_channel(1, "/a", "protobuf").is_err());
        let ch = f.add_channel(0, "/a", "json").expect("new");
        f.finish().expect("in memory");
        assert!(
            f.write(ch, 0, 0, 0, b"").is_err(),
            "a message after the footer"
        );
    }
}
