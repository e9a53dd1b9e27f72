//! A recording's messages, read in file order or one at a time by location: the common ground of MCAP files and
//! ROS 1 bags, so that [`super::RecordingDataset`] knows nothing of either container.

use std::path::Path;

use matfusion_core::Result;

use super::wire::Wire;

/// A topic of the recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Topic {
    /// Topic name (`/camera/rgb/image_color`).
    pub name: String,
    /// Message type (`sensor_msgs/Image`, `sensor_msgs/msg/Image`).
    pub type_name: String,
}

/// Where a message lies: its chunk and its rank among the chunk's messages. Chunks are the unit of compression in
/// both containers, so reading one message decompresses one chunk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MessageLocation {
    /// Index of the chunk in file order.
    pub chunk: usize,
    /// Rank of the message within its chunk.
    pub rank: usize,
}

/// A message as seen while scanning.
#[derive(Debug, Clone, Copy)]
pub struct LoggedMessage<'a> {
    /// Index into [`MessageLog::topics`].
    pub topic: usize,
    /// Time the recorder received it, nanoseconds.
    pub log_time_ns: u64,
    /// Where to read it again.
    pub location: MessageLocation,
    /// Serialised message.
    pub data: &'a [u8],
}

/// Read access to a recording.
pub trait MessageLog: Send + Sync {
    /// The file.
    fn path(&self) -> &Path;
    /// The serialisation of its messages.
    fn wire(&self) -> Wire;
    /// Its topics.
    fn topics(&self) -> &[Topic];
    /// Calls `visit` for every message in file order.
    fn scan(&self, visit: &mut dyn FnMut(LoggedMessage) -> Result<()>) -> Result<()>;
    /// Reads the message at `location` (of topic index `topic`, checked).
    fn read(&self, location: MessageLocation, topic: usize) -> Result<Vec<u8>>;
}

/// Writes a recording; [`RecordingWriter::finish`] completes it (indexes, summary) and renames it into place.
pub trait RecordingWriter {
    /// Declares a topic; returns its id for [`RecordingWriter::write`].
    fn add_topic(&mut self, topic: &str, type_name: &str) -> Result<u32>;
    /// Appends a message received at `time_ns`.
    fn write(&mut self, topic: u32, time_ns: u64, data: &[u8]) -> Result<()>;
    /// Writes indexes and moves the finished file to its target path.
    fn finish(self: Box<Self>) -> Result<()>;
}
