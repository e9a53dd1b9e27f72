//! ROS 1 bags (format 2.0, as TUM RGB-D distributes its sequences), read through the `rosbag` crate, and a small
//! writer of uncompressed bags.
//!
//! `rosbag` slices its memory map at the header's `index_pos` without checking it, so a truncated or unindexed bag
//! (a recorder that was killed) would panic inside it; [`Ros1Log::open`] reads the bag header itself first and
//! refuses such files with a hint.

use std::collections::{BTreeMap, HashMap};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use matfusion_core::{Error, Result};
use rosbag::{ChunkRecord, IndexRecord, MessageRecord, RosBag};

use super::definitions::ros1_definition;
use super::log::{LoggedMessage, MessageLocation, MessageLog, RecordingWriter, Topic};
use super::wire::Wire;
use crate::atomic::PendingFile;

const MAGIC: &[u8] = b"#ROSBAG V2.0\n";
const OP_MESSAGE: u8 = 0x02;
const OP_BAG_HEADER: u8 = 0x03;
const OP_INDEX: u8 = 0x04;
const OP_CHUNK: u8 = 0x05;
const OP_CHUNK_INFO: u8 = 0x06;
const OP_CONNECTION: u8 = 0x07;
/// rosbag pads the bag header record to this size so that it can be rewritten in place.
const BAG_HEADER_RECORD_LEN: usize = 4096;

/// An opened ROS 1 bag: connections and chunk positions read from its index section.
pub struct Ros1Log {
    path: PathBuf,
    bag: RosBag,
    chunk_positions: Vec<u64>,
    topics: Vec<Topic>,
    topic_of_connection: HashMap<u32, usize>,
}

/// The `index_pos` field of the bag header, checked against the file length.
fn checked_index_position(path: &Path) -> Result<u64> {
    let mut file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let file_len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut head = Vec::new();
    Read::by_ref(&mut file)
        .take(MAGIC.len() as u64 + 4 + BAG_HEADER_RECORD_LEN as u64)
        .read_to_end(&mut head)
        .map_err(|e| Error::io(path, e))?;
    if !head.starts_with(MAGIC) {
        return Err(Error::format(path, "not a ROS 1 bag (version 2.0 header missing)"));
    }
    let length_at = |at: usize| head.get(at..at + 4).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as u64);
    let fields_len = length_at(MAGIC.len()).ok_or_else(|| Error::format(path, "bag header is truncated"))? as usize;
    let fields = head
        .get(MAGIC.len() + 4..MAGIC.len() + 4 + fields_len)
        .ok_or_else(|| Error::format(path, "bag header is truncated"))?;
    // The records start after the header record (its fields, then its padding as data): an index position
    // inside it would make the record section end before it starts.
    let records_start = length_at(MAGIC.len() + 4 + fields_len)
        .map(|padding| (MAGIC.len() + 8 + fields_len) as u64 + padding)
        .ok_or_else(|| Error::format(path, "bag header is truncated"))?;
    let index_pos = header_fields(fields)
        .find(|(name, _)| *name == b"index_pos")
        .and_then(|(_, v)| <[u8; 8]>::try_from(v).ok())
        .map(u64::from_le_bytes)
        .ok_or_else(|| Error::format(path, "bag header has no index_pos"))?;
    if index_pos < records_start || index_pos > file_len {
        return Err(Error::format(
            path,
            format!("bag is not indexed or is truncated (index at {index_pos}, file {file_len} bytes): `rosbag reindex` repairs it"),
        ));
    }
    Ok(index_pos)
}

/// `name=value` fields of a record header, each prefixed by its length; stops at the first malformed one.
fn header_fields(mut bytes: &[u8]) -> impl Iterator<Item = (&[u8], &[u8])> {
    std::iter::from_fn(move || {
        let n = u32::from_le_bytes(bytes.get(..4)?.try_into().ok()?) as usize;
        let field = bytes.get(4..4 + n)?;
        bytes = &bytes[4 + n..];
        let eq = field.iter().position(|&b| b == b'=')?;
        Some((&field[..eq], &field[eq + 1..]))
    })
}

/// Called with (rank, connection, time ns, data) of each message in a chunk; returns whether to go on.
type ChunkVisitor<'v> = dyn FnMut(usize, u32, u64, &[u8]) -> Result<bool> + 'v;

/// A written chunk as the index section lists it.
struct WrittenChunk {
    position: u64,
    start_ns: u64,
    end_ns: u64,
    /// (connection, messages) pairs.
    counts: Vec<(u32, u32)>,
}

impl Ros1Log {
    /// Opens `path`.
    pub fn open(path: &Path) -> Result<Self> {
        checked_index_position(path)?;
        let bag = RosBag::new(path).map_err(|e| Error::format(path, format!("not a readable ROS 1 bag: {e}")))?;
        let mut topics = Vec::new();
        let mut topic_of_connection = HashMap::new();
        let mut chunk_positions = Vec::new();
        for record in bag.index_records() {
            match record.map_err(|e| Error::format(path, format!("corrupt bag index: {e}")))? {
                IndexRecord::Connection(c) => {
                    topic_of_connection.insert(c.id, topics.len());
                    topics.push(Topic { name: c.topic.to_string(), type_name: c.tp.to_string() });
                }
                IndexRecord::ChunkInfo(info) => chunk_positions.push(info.chunk_pos),
                IndexRecord::IndexData(_) => {}
            }
        }
        chunk_positions.sort_unstable();
        Ok(Ros1Log { path: path.to_path_buf(), bag, chunk_positions, topics, topic_of_connection })
    }

    /// Calls `visit(rank, connection, time, data)` for every message of chunk `chunk`.
    fn for_each_in_chunk(&self, chunk: usize, visit: &mut ChunkVisitor) -> Result<()> {
        let corrupt = |e: rosbag::Error| Error::format(&self.path, format!("corrupt bag chunk {chunk}: {e}"));
        let position =
            *self.chunk_positions.get(chunk).ok_or_else(|| Error::format(&self.path, format!("no chunk {chunk}")))?;
        let mut records = self.bag.chunk_records();
        records.seek(position).map_err(corrupt)?;
        let Some(ChunkRecord::Chunk(data)) = records.next().transpose().map_err(corrupt)? else {
            return Err(Error::format(&self.path, format!("index points at a non-chunk record ({position})")));
        };
        let mut rank = 0;
        for record in data.messages() {
            if let MessageRecord::MessageData(m) = record.map_err(corrupt)? {
                if !visit(rank, m.conn_id, m.time, m.data)? {
                    break;
                }
                rank += 1;
            }
        }
        Ok(())
    }
}

impl MessageLog for Ros1Log {
    fn path(&self) -> &Path {
        &self.path
    }

    fn wire(&self) -> Wire {
        Wire::Ros1
    }

    fn topics(&self) -> &[Topic] {
        &self.topics
    }

    fn scan(&self, visit: &mut dyn FnMut(LoggedMessage) -> Result<()>) -> Result<()> {
        for chunk in 0..self.chunk_positions.len() {
            self.for_each_in_chunk(chunk, &mut |rank, connection, time, data| {
                if let Some(&topic) = self.topic_of_connection.get(&connection) {
                    let location = MessageLocation { chunk, rank };
                    visit(LoggedMessage { topic, log_time_ns: time, location, data })?;
                }
                Ok(true)
            })?;
        }
        Ok(())
    }

    fn read(&self, location: MessageLocation, topic: usize) -> Result<Vec<u8>> {
        let mut found = None;
        self.for_each_in_chunk(location.chunk, &mut |rank, connection, _, data| {
            if rank == location.rank {
                if self.topic_of_connection.get(&connection) == Some(&topic) {
                    found = Some(data.to_vec());
                }
                return Ok(false);
            }
            Ok(true)
        })?;
        found.ok_or_else(|| {
            Error::format(&self.path, format!("no message at chunk {} rank {}", location.chunk, location.rank))
        })
    }
}

/// Header fields, each `name=value` prefixed by its length.
fn header_block(fields: &[(&str, &[u8])]) -> Vec<u8> {
    let mut header = Vec::new();
    for (name, value) in fields {
        header.extend_from_slice(&((name.len() + 1 + value.len()) as u32).to_le_bytes());
        header.extend_from_slice(name.as_bytes());
        header.push(b'=');
        header.extend_from_slice(value);
    }
    header
}

/// A record: header fields, then data, each prefixed by its length.
fn record(fields: &[(&str, &[u8])], data: &[u8]) -> Vec<u8> {
    let header = header_block(fields);
    let mut out = Vec::with_capacity(8 + header.len() + data.len());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(data.len() as u32).to_le_bytes());
    out.extend_from_slice(data);
    out
}

fn ros_time(ns: u64) -> [u8; 8] {
    let mut t = [0; 8];
    t[..4].copy_from_slice(&((ns / 1_000_000_000) as u32).to_le_bytes());
    t[4..].copy_from_slice(&((ns % 1_000_000_000) as u32).to_le_bytes());
    t
}

struct ConnectionInfo {
    topic: String,
    type_name: String,
    definition: String,
    md5: &'static str,
}

impl ConnectionInfo {
    fn record(&self, id: u32) -> Vec<u8> {
        // A connection record's data is a second block of header fields: what the publisher announced.
        let data = header_block(&[
            ("topic", self.topic.as_bytes()),
            ("type", self.type_name.as_bytes()),
            ("md5sum", self.md5.as_bytes()),
            ("message_definition", self.definition.as_bytes()),
        ]);
        record(&[("op", &[OP_CONNECTION]), ("conn", &id.to_le_bytes()), ("topic", self.topic.as_bytes())], &data)
    }
}

/// Chunk being filled: its records, and per connection the (time, offset) index entries.
#[derive(Default)]
struct OpenChunk {
    records: Vec<u8>,
    index: BTreeMap<u32, Vec<(u64, u32)>>,
    start_ns: u64,
    end_ns: u64,
}

/// Writes a ROS 1 bag with uncompressed chunks of about 1 MiB and a full index, readable by `rosbag` tools.
pub struct Ros1BagWriter {
    file: PendingFile,
    position: u64,
    connections: Vec<ConnectionInfo>,
    connection_written: Vec<bool>,
    chunk: OpenChunk,
    /// (position, start, end, messages per connection) of every written chunk.
    chunk_infos: Vec<WrittenChunk>,
}

const CHUNK_TARGET_BYTES: usize = 1 << 20;

impl Ros1BagWriter {
    /// Starts `path` (it appears only after [`RecordingWriter::finish`]).
    pub fn create(path: &Path) -> Result<Self> {
        let mut writer = Ros1BagWriter {
            file: PendingFile::create(path)?,
            position: 0,
            connections: Vec::new(),
            connection_written: Vec::new(),
            chunk: OpenChunk::default(),
            chunk_infos: Vec::new(),
        };
        // Placeholder header, rewritten by finish with the real index position and counts.
        writer.put(MAGIC)?;
        writer.put(&bag_header(0, 0, 0))?;
        Ok(writer)
    }

    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        self.file.write_all(bytes).map_err(|e| Error::io(self.file.target(), e))?;
        self.position += bytes.len() as u64;
        Ok(())
    }

    fn flush_chunk(&mut self) -> Result<()> {
        if self.chunk.records.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::take(&mut self.chunk);
        let position = self.position;
        let size = (chunk.records.len() as u32).to_le_bytes();
        self.put(&record(&[("op", &[OP_CHUNK]), ("compression", b"none"), ("size", &size)], &chunk.records))?;
        let mut counts = Vec::new();
        for (connection, entries) in &chunk.index {
            let mut data = Vec::with_capacity(entries.len() * 12);
            for &(time, offset) in entries {
                data.extend_from_slice(&ros_time(time));
                data.extend_from_slice(&offset.to_le_bytes());
            }
            let count = entries.len() as u32;
            let fields: [(&str, &[u8]); 4] = [
                ("op", &[OP_INDEX]),
                ("ver", &1u32.to_le_bytes()),
                ("conn", &connection.to_le_bytes()),
                ("count", &count.to_le_bytes()),
            ];
            self.put(&record(&fields, &data))?;
            counts.push((*connection, count));
        }
        self.chunk_infos.push(WrittenChunk { position, start_ns: chunk.start_ns, end_ns: chunk.end_ns, counts });
        Ok(())
    }
}

fn chunk_info_record(chunk: &WrittenChunk) -> Vec<u8> {
    let WrittenChunk { position, start_ns: start, end_ns: end, counts } = chunk;
    let data: Vec<u8> = counts.iter().flat_map(|(c, n)| c.to_le_bytes().into_iter().chain(n.to_le_bytes())).collect();
    let count = counts.len() as u32;
    let fields: [(&str, &[u8]); 6] = [
        ("op", &[OP_CHUNK_INFO]),
        ("ver", &1u32.to_le_bytes()),
        ("chunk_pos", &position.to_le_bytes()),
        ("start_time", &ros_time(*start)),
        ("end_time", &ros_time(*end)),
        ("count", &count.to_le_bytes()),
    ];
    record(&fields, &data)
}

fn bag_header(index_pos: u64, connections: u32, chunks: u32) -> Vec<u8> {
    let fields: [(&str, &[u8]); 4] = [
        ("op", &[OP_BAG_HEADER]),
        ("index_pos", &index_pos.to_le_bytes()),
        ("conn_count", &connections.to_le_bytes()),
        ("chunk_count", &chunks.to_le_bytes()),
    ];
    let header_len = record(&fields, &[]).len();
    record(&fields, &vec![b' '; BAG_HEADER_RECORD_LEN - header_len])
}

impl RecordingWriter for Ros1BagWriter {
    fn add_topic(&mut self, topic: &str, type_name: &str) -> Result<u32> {
        let (definition, md5) =
            ros1_definition(type_name).ok_or_else(|| Error::Invalid(format!("no ROS 1 definition for {type_name}")))?;
        self.connections.push(ConnectionInfo { topic: topic.into(), type_name: type_name.into(), definition, md5 });
        self.connection_written.push(false);
        Ok(self.connections.len() as u32 - 1)
    }

    fn write(&mut self, topic: u32, time_ns: u64, data: &[u8]) -> Result<()> {
        let info = self
            .connections
            .get(topic as usize)
            .ok_or_else(|| Error::Invalid(format!("bag topic id {topic} was never added")))?;
        if !self.connection_written[topic as usize] {
            // Readers that scan chunks learn a connection before its first message.
            let connection = info.record(topic);
            self.chunk.records.extend_from_slice(&connection);
            self.connection_written[topic as usize] = true;
        }
        if self.chunk.index.is_empty() {
            (self.chunk.start_ns, self.chunk.end_ns) = (time_ns, time_ns);
        }
        self.chunk.start_ns = self.chunk.start_ns.min(time_ns);
        self.chunk.end_ns = self.chunk.end_ns.max(time_ns);
        let offset = self.chunk.records.len() as u32;
        self.chunk.index.entry(topic).or_default().push((time_ns, offset));
        let time = ros_time(time_ns);
        let message = record(&[("op", &[OP_MESSAGE]), ("conn", &topic.to_le_bytes()), ("time", &time)], data);
        self.chunk.records.extend_from_slice(&message);
        if self.chunk.records.len() >= CHUNK_TARGET_BYTES {
            self.flush_chunk()?;
        }
        Ok(())
    }

    fn finish(mut self: Box<Self>) -> Result<()> {
        self.flush_chunk()?;
        let index_pos = self.position;
        let connections: Vec<Vec<u8>> =
            self.connections.iter().enumerate().map(|(id, c)| c.record(id as u32)).collect();
        for connection in &connections {
            self.put(connection)?;
        }
        let chunk_infos: Vec<Vec<u8>> = self.chunk_infos.iter().map(chunk_info_record).collect();
        for info in &chunk_infos {
            self.put(info)?;
        }
        let header = bag_header(index_pos, self.connections.len() as u32, self.chunk_infos.len() as u32);
        let target = self.file.target().to_path_buf();
        (|| {
            self.file.seek(SeekFrom::Start(MAGIC.len() as u64))?;
            self.file.write_all(&header)
        })()
        .map_err(|e| Error::io(&target, e))?;
        self.file.commit()
    }
}
