//! Reader for PyTorch's legacy (pre-1.6, non-zip) `torch.save` format: four pickles (magic number, protocol
//! version, system info, the object) followed by a pickled list of storage keys and, for each key in that order,
//! an `i64` element count and the storage's raw little-endian bytes.
//!
//! Only what state dicts need is understood: a small pickle machine (protocol 2 opcodes), persistent ids naming
//! storages, and `torch._utils._rebuild_tensor_v2`, whose strides are honoured when the tensor is copied out —
//! the EfficientNet-Lite0 checkpoint DESIGN.md names stores convolution kernels with TensorFlow's strides.

use std::collections::HashMap;

/// A float tensor read from a checkpoint, copied out in row-major (C) order.
#[derive(Debug, Clone, PartialEq)]
pub struct HostTensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// Values in row-major order.
    pub values: Vec<f32>,
}

/// Why a checkpoint could not be read; the message names the file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct CheckpointError {
    /// The file.
    pub path: String,
    /// What is wrong with it.
    pub message: String,
}

#[derive(Debug, Clone)]
enum Value {
    None,
    Bool(bool),
    Int(i128),
    /// A float; its value is not needed by state dicts.
    Float,
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    Storage {
        key: String,
        dtype: String,
    },
    Tensor(TensorRef),
    /// A call we do not interpret (kept so unknown structure fails only where it is used).
    Opaque,
}

#[derive(Debug, Clone)]
struct TensorRef {
    key: String,
    dtype: String,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

struct Unpickler<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
}

type Fallible<T> = std::result::Result<T, String>;

impl<'a> Unpickler<'a> {
    fn new(data: &'a [u8], pos: usize) -> Self {
        Unpickler { data, pos, stack: Vec::new(), marks: Vec::new(), memo: HashMap::new() }
    }

    fn take(&mut self, n: usize) -> Fallible<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len()).ok_or("truncated pickle")?;
        let bytes = &self.data[self.pos..end];
        self.pos = end;
        Ok(bytes)
    }

    fn u8(&mut self) -> Fallible<u8> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Fallible<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().map_err(|_| "truncated")?))
    }

    fn u32(&mut self) -> Fallible<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().map_err(|_| "truncated")?))
    }

    fn line(&mut self) -> Fallible<String> {
        let rest = &self.data[self.pos..];
        let end = rest.iter().position(|&b| b == b'\n').ok_or("unterminated line in pickle")?;
        self.pos += end + 1;
        String::from_utf8(rest[..end].to_vec()).map_err(|_| "non-UTF-8 name in pickle".into())
    }

    fn text(&mut self, n: usize) -> Fallible<Value> {
        let bytes = self.take(n)?;
        Ok(Value::Str(String::from_utf8_lossy(bytes).into_owned()))
    }

    fn pop(&mut self) -> Fallible<Value> {
        self.stack.pop().ok_or_else(|| "pickle stack underflow".into())
    }

    fn pop_mark(&mut self) -> Fallible<Vec<Value>> {
        let mark = self.marks.pop().ok_or("pickle mark missing")?;
        if mark > self.stack.len() {
            return Err("pickle mark beyond stack".into());
        }
        Ok(self.stack.split_off(mark))
    }

    fn top_mut(&mut self) -> Fallible<&mut Value> {
        self.stack.last_mut().ok_or_else(|| "pickle stack underflow".into())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Fallible<()> {
        if !items.len().is_multiple_of(2) {
            return Err("odd number of dict items".into());
        }
        match self.top_mut()? {
            Value::Dict(entries) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    entries.push((k, v));
                }
                Ok(())
            }
            _ => Err("SETITEMS on a non-dict".into()),
        }
    }

    fn append(&mut self, items: Vec<Value>) -> Fallible<()> {
        match self.top_mut()? {
            Value::List(list) => {
                list.extend(items);
                Ok(())
            }
            _ => Err("APPEND on a non-list".into()),
        }
    }

    /// Runs to STOP and returns the object.
    fn load(&mut self) -> Fallible<Value> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?; // PROTO n
                }
                0x95 => {
                    self.take(8)?; // FRAME
                }
                b'.' => return self.pop(),
                b'(' => self.marks.push(self.stack.len()),
                b'}' => self.stack.push(Value::Dict(Vec::new())),
                b']' => self.stack.push(Value::List(Vec::new())),
                b')' => self.stack.push(Value::Tuple(Vec::new())),
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool(true)),
                0x89 => self.stack.push(Value::Bool(false)),
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Value::Int(v as i128))
                }
                b'M' => {
                    let v = self.u16()?;
                    self.stack.push(Value::Int(v as i128))
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    self.stack.push(Value::Int(v as i128))
                }
                0x8a => {
                    // LONG1: n little-endian two's-complement bytes
                    let n = self.u8()? as usize;
                    let bytes = self.take(n)?;
                    let mut v: i128 = 0;
                    for (i, &b) in bytes.iter().enumerate().take(16) {
                        v |= (b as i128) << (8 * i);
                    }
                    if n > 0 && n < 16 && bytes[n - 1] & 0x80 != 0 {
                        v -= 1i128 << (8 * n);
                    }
                    self.stack.push(Value::Int(v))
                }
                b'G' => {
                    self.take(8)?;
                    self.stack.push(Value::Float)
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.text(n)?;
                    self.stack.push(v)
                }
                0x8c | b'U' => {
                    let n = self.u8()? as usize;
                    let v = self.text(n)?;
                    self.stack.push(v)
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let v = self.text(n)?;
                    self.stack.push(v)
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    let v = self.stack.last().cloned().ok_or("BINPUT on empty stack")?;
                    self.memo.insert(i, v);
                }
                b'r' => {
                    let i = self.u32()?;
                    let v = self.stack.last().cloned().ok_or("LONG_BINPUT on empty stack")?;
                    self.memo.insert(i, v);
                }
                0x94 => {
                    let i = self.memo.len() as u32;
                    let v = self.stack.last().cloned().ok_or("MEMOIZE on empty stack")?;
                    self.memo.insert(i, v);
                }
                b'h' => {
                    let i = self.u8()? as u32;
                    self.stack.push(self.memo.get(&i).cloned().ok_or("BINGET of unknown memo")?)
                }
                b'j' => {
                    let i = self.u32()?;
                    self.stack.push(self.memo.get(&i).cloned().ok_or("LONG_BINGET of unknown memo")?)
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(items))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err("TUPLEn on a short stack".into());
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(items))
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?
                }
                b'a' => {
                    let v = self.pop()?;
                    self.append(vec![v])?
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.append(items)?
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.stack.push(Value::Global(module, name))
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Value::Global(m, n)),
                        _ => return Err("STACK_GLOBAL without names".into()),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.stack.push(persistent_load(pid)?)
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    self.stack.push(reduce(callable, args)?)
                }
                b'b' => {
                    self.pop()?; // BUILD: state of an OrderedDict (`_metadata`) — not needed
                }
                b'0' => {
                    self.pop()?;
                }
                _ => return Err(format!("unsupported pickle opcode 0x{op:02x} at byte {}", self.pos - 1)),
            }
        }
    }
}

fn persistent_load(pid: Value) -> Fallible<Value> {
    // ('storage', torch.FloatStorage, key, location, numel[, view metadata])
    if let Value::Tuple(items) = pid {
        if let [Value::Str(kind), Value::Global(_, dtype), Value::Str(key), ..] = items.as_slice() {
            if kind == "storage" {
                return Ok(Value::Storage { key: key.clone(), dtype: dtype.clone() });
            }
        }
    }
    Err("unsupported persistent id (not a torch storage)".into())
}

fn usizes(v: &Value) -> Fallible<Vec<usize>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|x| match x {
                Value::Int(i) => usize::try_from(*i).map_err(|_| "negative size".to_string()),
                _ => Err("negative or non-integer size".to_string()),
            })
            .collect(),
        _ => Err("size is not a tuple".into()),
    }
}

fn reduce(callable: Value, args: Value) -> Fallible<Value> {
    let Value::Global(module, name) = callable else { return Ok(Value::Opaque) };
    let args = match args {
        Value::Tuple(a) => a,
        _ => return Err(format!("{module}.{name}: arguments are not a tuple")),
    };
    match (module.as_str(), name.as_str()) {
        ("collections", "OrderedDict") => Ok(Value::Dict(Vec::new())),
        ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
            let [storage, offset, size, stride, ..] = args.as_slice() else {
                return Err("_rebuild_tensor with too few arguments".into());
            };
            let Value::Storage { key, dtype } = storage else { return Err("tensor without storage".into()) };
            let Value::Int(offset) = offset else { return Err("tensor offset is not an integer".into()) };
            Ok(Value::Tensor(TensorRef {
                key: key.clone(),
                dtype: dtype.clone(),
                offset: usize::try_from(*offset).map_err(|_| "negative tensor offset")?,
                shape: usizes(size)?,
                stride: usizes(stride)?,
            }))
        }
        _ => Ok(Value::Opaque),
    }
}

/// Reads every float tensor of a legacy `torch.save` state dict (optionally nested under `state_dict`), keyed by
/// its name. Integer tensors (`num_batches_tracked`) are skipped.
pub fn read_legacy_state_dict(bytes: &[u8], path: &str) -> Result<HashMap<String, HostTensor>, CheckpointError> {
    let fail = |message: String| CheckpointError { path: path.to_string(), message };
    if bytes.starts_with(b"PK\x03\x04") {
        return Err(fail(
            "a zip-format (PyTorch ≥ 1.6) checkpoint: convert it to safetensors (safetensors.torch.save_file) and \
             import that"
                .into(),
        ));
    }
    let mut pos = 0;
    let next = |pos: &mut usize| -> Result<Value, CheckpointError> {
        let mut u = Unpickler::new(bytes, *pos);
        let v = u.load().map_err(|e| fail(format!("not a legacy PyTorch checkpoint: {e}")))?;
        *pos = u.pos;
        Ok(v)
    };
    if !matches!(next(&mut pos)?, Value::Int(0x1950a86a20f9469cfc6c)) {
        return Err(fail("does not start with PyTorch's magic number".into()));
    }
    next(&mut pos)?; // protocol version
    let sys_info = next(&mut pos)?;
    if let Value::Dict(entries) = &sys_info {
        let big_endian =
            entries.iter().any(|(k, v)| matches!((k, v), (Value::Str(k), Value::Bool(false)) if k == "little_endian"));
        if big_endian {
            return Err(fail("big-endian checkpoints are not supported".into()));
        }
    }
    let object = next(&mut pos)?;
    let keys = match next(&mut pos)? {
        Value::List(keys) => keys,
        _ => return Err(fail("storage key list missing".into())),
    };
    let mut storages: HashMap<String, (usize, usize)> = HashMap::new(); // key → (byte offset, element count)
    for key in keys {
        let Value::Str(key) = key else { return Err(fail("storage key is not a string".into())) };
        let count = bytes
            .get(pos..pos + 8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap_or_default()))
            .filter(|&n| n >= 0)
            .ok_or_else(|| fail(format!("storage {key}: truncated size")))? as usize;
        pos += 8;
        // The element size comes from the tensors that use the storage (f32 for weights, i64 for BN counters).
        let len = count
            .checked_mul(storage_element_size(&object, &key))
            .ok_or_else(|| fail("storage size overflows".into()))?;
        if pos.checked_add(len).is_none_or(|end| end > bytes.len()) {
            return Err(fail(format!(
                "storage {key} is truncated ({len} bytes from offset {pos}, file {})",
                bytes.len()
            )));
        }
        storages.insert(key, (pos, count));
        pos += len;
    }
    let entries = match object {
        Value::Dict(entries) => entries,
        _ => return Err(fail("the checkpoint is not a state dict".into())),
    };
    let entries = match entries.iter().find(|(k, _)| matches!(k, Value::Str(s) if s == "state_dict")) {
        Some((_, Value::Dict(inner))) => inner.clone(),
        _ => entries,
    };
    let mut tensors = HashMap::new();
    for (name, value) in entries {
        let (Value::Str(name), Value::Tensor(t)) = (name, value) else { continue };
        if t.dtype != "FloatStorage" {
            continue;
        }
        let &(start, count) = storages.get(&t.key).ok_or_else(|| fail(format!("{name}: storage {} missing", t.key)))?;
        // A storage sized by another tensor's smaller dtype may hold fewer than `count` f32s.
        let storage = count.checked_mul(4).and_then(|n| bytes.get(start..start.checked_add(n)?));
        let values = storage
            .and_then(|storage| gather_strided(storage, &t))
            .ok_or_else(|| fail(format!("{name}: shape {:?} / strides {:?} exceed its storage", t.shape, t.stride)))?;
        tensors.insert(name, HostTensor { shape: t.shape.clone(), values });
    }
    Ok(tensors)
}

/// Bytes per element of the storage named `key` (4 for float storages; 8 for the integer counters).
fn storage_element_size(object: &Value, key: &str) -> usize {
    fn find(v: &Value, key: &str) -> Option<usize> {
        match v {
            Value::Tensor(t) if t.key == key => Some(dtype_size(&t.dtype)),
            Value::Dict(entries) => entries.iter().find_map(|(_, v)| find(v, key)),
            Value::List(items) | Value::Tuple(items) => items.iter().find_map(|v| find(v, key)),
            _ => None,
        }
    }
    find(object, key).unwrap_or(4)
}

fn dtype_size(dtype: &str) -> usize {
    match dtype {
        "DoubleStorage" | "LongStorage" => 8,
        "HalfStorage" | "ShortStorage" | "BFloat16Storage" => 2,
        "ByteStorage" | "CharStorage" | "BoolStorage" => 1,
        _ => 4,
    }
}

/// Copies a strided f32 view into row-major order; `None` when an index falls outside the storage.
fn gather_strided(storage: &[u8], t: &TensorRef) -> Option<Vec<f32>> {
    let numel = t.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d))?;
    let elements = storage.len() / 4;
    // Every element is read from the storage, so a shape larger than it (possible only with zero strides) is not
    // allocated up front.
    let mut values = Vec::with_capacity(numel.min(elements));
    let mut index = vec![0usize; t.shape.len()];
    for _ in 0..numel {
        let at = index.iter().zip(&t.stride).try_fold(t.offset, |at, (i, s)| at.checked_add(i.checked_mul(*s)?))?;
        if at >= elements {
            return None;
        }
        values.push(f32::from_le_bytes(storage[4 * at..4 * at + 4].try_into().ok()?));
        for d in (0..index.len()).rev() {
            index[d] += 1;
            if index[d] < t.shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    Some(values)
}

/// Reads a legacy checkpoint file (see [`read_legacy_state_dict`]).
pub fn read_legacy_checkpoint(path: &std::path::Path) -> Result<HashMap<String, HostTensor>, CheckpointError> {
    let bytes = std::fs::read(path)
        .map_err(|e| CheckpointError { path: path.display().to_string(), message: format!("cannot read: {e}") })?;
    read_legacy_state_dict(&bytes, &path.display().to_string())
}
