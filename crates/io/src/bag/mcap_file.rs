//! MCAP files (ROS 2's default bag storage since Iron) with CDR-encoded messages, through the `mcap` crate.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use matfusion_core::{Error, Result};
use mcap::read::Summary;
use mcap::records::ChunkIndex;

use super::definitions::ros2_definition;
use super::log::{LoggedMessage, MessageLocation, MessageLog, RecordingWriter, Topic};
use super::wire::Wire;
use crate::atomic::PendingFile;

/// An opened MCAP file: memory-mapped, its summary (channels, chunk index) read once.
pub struct McapLog {
    path: PathBuf,
    map: memmap2::Mmap,
    summary: Summary,
    /// Chunks in file order.
    chunks: Vec<ChunkIndex>,
    topics: Vec<Topic>,
    topic_of_channel: HashMap<u16, usize>,
}

impl McapLog {
    /// Opens `path`. Files without a summary section (a recorder that was killed) are refused with a hint.
    pub fn open(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        // SAFETY: the map is only read. As with any mapped reader, another process truncating the file while we
        // read it would fault; recordings are not modified while they are replayed.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::io(path, e))?;
        let bad = |e: mcap::McapError| {
            if map.starts_with(mcap::MAGIC) {
                Error::format(
                    path,
                    format!(
                        "truncated or corrupt MCAP file ({e}); `mcap recover` repairs a recording that was not closed"
                    ),
                )
            } else {
                Error::format(path, format!("not an MCAP file ({e})"))
            }
        };
        let summary = Summary::read(&map).map_err(bad)?.ok_or_else(|| {
            Error::format(
                path,
                "MCAP file has no summary section (the recording was not closed; `mcap recover` repairs it)",
            )
        })?;
        let mut chunks = summary.chunk_indexes.clone();
        chunks.sort_by_key(|c| c.chunk_start_offset);
        // mcap slices the file at each index's chunk without checking it: a chunk record is at least its opcode
        // and length (9 bytes) and must end inside the file.
        let outside = |c: &mcap::records::ChunkIndex| {
            c.chunk_length < 9
                || c.chunk_start_offset.checked_add(c.chunk_length).is_none_or(|end| end > map.len() as u64)
        };
        if let Some(c) = chunks.iter().find(|c| outside(c)) {
            return Err(Error::format(
                path,
                format!(
                    "corrupt MCAP summary: chunk at {} of {} bytes in a {}-byte file",
                    c.chunk_start_offset,
                    c.chunk_length,
                    map.len()
                ),
            ));
        }
        let messages = summary.stats.as_ref().map_or(0, |s| s.message_count);
        if chunks.is_empty() && messages > 0 {
            return Err(Error::format(
                path,
                "MCAP messages outside chunks are not supported (rewrite it with chunking)",
            ));
        }
        let mut channels: Vec<_> = summary.channels.values().cloned().collect();
        channels.sort_by_key(|c| c.id);
        let mut topics = Vec::new();
        let mut topic_of_channel = HashMap::new();
        for channel in channels {
            // A channel that is not CDR (JSON, protobuf) is kept out of the topic list: nothing here decodes it.
            if channel.message_encoding != "cdr" {
                continue;
            }
            let type_name = channel.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default();
            topic_of_channel.insert(channel.id, topics.len());
            topics.push(Topic { name: channel.topic.clone(), type_name });
        }
        Ok(McapLog { path: path.to_path_buf(), map, summary, chunks, topics, topic_of_channel })
    }

    fn error(&self, e: mcap::McapError) -> Error {
        Error::format(&self.path, format!("corrupt MCAP data: {e}"))
    }
}

impl MessageLog for McapLog {
    fn path(&self) -> &Path {
        &self.path
    }

    fn wire(&self) -> Wire {
        Wire::Cdr
    }

    fn topics(&self) -> &[Topic] {
        &self.topics
    }

    fn scan(&self, visit: &mut dyn FnMut(LoggedMessage) -> Result<()>) -> Result<()> {
        for (chunk, index) in self.chunks.iter().enumerate() {
            let messages = self.summary.stream_chunk(&self.map, index).map_err(|e| self.error(e))?;
            for (rank, message) in messages.enumerate() {
                let message = message.map_err(|e| self.error(e))?;
                let Some(&topic) = self.topic_of_channel.get(&message.channel.id) else { continue };
                visit(LoggedMessage {
                    topic,
                    log_time_ns: message.log_time,
                    location: MessageLocation { chunk, rank },
                    data: &message.data,
                })?;
            }
        }
        Ok(())
    }

    fn read(&self, location: MessageLocation, topic: usize) -> Result<Vec<u8>> {
        let missing =
            || Error::format(&self.path, format!("no message at chunk {} rank {}", location.chunk, location.rank));
        let index = self.chunks.get(location.chunk).ok_or_else(missing)?;
        let message = self
            .summary
            .stream_chunk(&self.map, index)
            .map_err(|e| self.error(e))?
            .nth(location.rank)
            .ok_or_else(missing)?
            .map_err(|e| self.error(e))?;
        if self.topic_of_channel.get(&message.channel.id) != Some(&topic) {
            return Err(missing());
        }
        Ok(message.data.into_owned())
    }
}

/// Writes an MCAP file with `ros2msg` schemas and CDR messages (zstd-compressed chunks, indexed, with summary).
pub struct McapWriter {
    path: PathBuf,
    writer: mcap::Writer<PendingFile>,
    channels: Vec<u16>,
    sequence: u32,
}

impl McapWriter {
    /// Starts `path` (it appears only after [`RecordingWriter::finish`]).
    pub fn create(path: &Path) -> Result<Self> {
        let file = PendingFile::create(path)?;
        let writer = mcap::WriteOptions::new()
            .profile("ros2")
            .library("matfusion")
            .compression(Some(mcap::Compression::Zstd))
            .create(file)
            .map_err(|e| Error::format(path, e.to_string()))?;
        Ok(McapWriter { path: path.to_path_buf(), writer, channels: Vec::new(), sequence: 0 })
    }

    fn error(&self, e: mcap::McapError) -> Error {
        Error::format(&self.path, e.to_string())
    }
}

impl RecordingWriter for McapWriter {
    fn add_topic(&mut self, topic: &str, type_name: &str) -> Result<u32> {
        let definition = ros2_definition(type_name)
            .ok_or_else(|| Error::Invalid(format!("no message definition for {type_name}")))?;
        let schema = self.writer.add_schema(type_name, "ros2msg", definition.as_bytes()).map_err(|e| self.error(e))?;
        let channel = self.writer.add_channel(schema, topic, "cdr", &BTreeMap::new()).map_err(|e| self.error(e))?;
        self.channels.push(channel);
        Ok(self.channels.len() as u32 - 1)
    }

    fn write(&mut self, topic: u32, time_ns: u64, data: &[u8]) -> Result<()> {
        let channel_id = *self
            .channels
            .get(topic as usize)
            .ok_or_else(|| Error::Invalid(format!("MCAP topic id {topic} was never added")))?;
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: time_ns,
            publish_time: time_ns,
        };
        self.writer.write_to_known_channel(&header, data).map_err(|e| self.error(e))
    }

    fn finish(mut self: Box<Self>) -> Result<()> {
        self.writer.finish().map_err(|e| self.error(e))?;
        self.writer.into_inner().commit()
    }
}
