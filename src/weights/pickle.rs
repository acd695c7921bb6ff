//! A restricted pickle reader for `torch.save` checkpoints: it builds values, never runs code.
//!
//! Python's unpickler imports whatever global a file names and calls it, so opening an untrusted
//! checkpoint with it can run arbitrary code. This reader knows a short list of globals
//! (`OrderedDict`, torch's tensor rebuild helpers and storage types); any other global becomes an
//! inert [`Value::Opaque`] that nothing calls. Tensors come out as [`TensorRef`]s pointing at a
//! storage record in the archive; reading the bytes is the caller's job.

use std::fmt;

/// Scalar type of a torch storage, from its legacy class name (`torch.FloatStorage`, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageDtype {
    F16,
    BF16,
    F32,
    F64,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageDtype {
    fn from_class(name: &str) -> Option<Self> {
        Some(match name {
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "FloatStorage" => Self::F32,
            "DoubleStorage" => Self::F64,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }
}

/// A tensor as `torch._utils._rebuild_tensor_v2` describes it: a strided view into a storage.
#[derive(Debug, Clone, PartialEq)]
pub struct TensorRef {
    /// Name of the storage record (`<archive>/data/<key>`).
    pub storage_key: String,
    pub dtype: StorageDtype,
    /// Offset into the storage, in elements.
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

/// What a pickle can hold, as far as a checkpoint needs.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Dicts and OrderedDicts alike, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// A global this reader will not call, by its dotted name.
    Global(String),
    /// The never-computed result of calling an unknown global.
    Opaque(String),
    /// A storage named by a persistent id.
    Storage {
        key: String,
        dtype: StorageDtype,
    },
    Tensor(TensorRef),
}

impl Value {
    /// How much a copy of this value costs: one per node, plus its text and bytes in words.
    fn weight(&self) -> usize {
        match self {
            Value::Str(s) | Value::Global(s) | Value::Opaque(s) => 1 + s.len() / 8,
            Value::Bytes(b) => 1 + b.len() / 8,
            Value::Tuple(v) | Value::List(v) => 1 + v.iter().map(Value::weight).sum::<usize>(),
            Value::Dict(items) => {
                1 + items.iter().map(|(k, v)| k.weight() + v.weight()).sum::<usize>()
            }
            Value::Storage { key, .. } => 1 + key.len() / 8,
            Value::Tensor(t) => 1 + t.storage_key.len() / 8 + t.shape.len() / 4,
            _ => 1,
        }
    }

    /// Look up a string key in a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => {
                items.iter().find(|(k, _)| matches!(k, Value::Str(s) if s == key)).map(|(_, v)| v)
            }
            _ => None,
        }
    }

    /// A short name of the variant, for error messages.
    pub fn kind(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(_) => "bool".into(),
            Value::Int(_) => "int".into(),
            Value::Float(_) => "float".into(),
            Value::Str(_) => "str".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::Tuple(_) => "tuple".into(),
            Value::List(_) => "list".into(),
            Value::Dict(_) => "dict".into(),
            Value::Global(g) => format!("global {g}"),
            Value::Opaque(g) => format!("object built by {g}"),
            Value::Storage { .. } => "storage".into(),
            Value::Tensor(_) => "tensor".into(),
        }
    }
}

/// Why a pickle could not be read.
#[derive(Debug, Clone, PartialEq)]
pub struct PickleError {
    /// Byte offset of the opcode that failed.
    pub at: usize,
    pub what: String,
}

impl fmt::Display for PickleError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} (at byte {} of the pickle)", self.what, self.at)
    }
}

impl std::error::Error for PickleError {}

/// Stack entries: values, plus the MARK sentinel.
enum Slot {
    Mark,
    Val(Value),
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    op_at: usize,
    stack: Vec<Slot>,
    memo: std::collections::HashMap<u32, Value>,
    /// What the memo and DUP may still copy, in [`Value::weight`] units: copies of copies grow
    /// exponentially (a few hundred bytes can ask for terabytes), so they are bounded by the
    /// pickle's own size.
    copy_budget: usize,
    /// Where a value nested deeper than [`MAX_NESTING`] was built, if one was.
    too_deep: Option<usize>,
}

/// How deeply values may nest. A checkpoint nests a few levels; a pickle of 10⁵ nested tuples
/// parses in a blink but would overflow the stack when dropped (or compared, or printed), since
/// those walk the nest recursively.
const MAX_NESTING: usize = 64;

/// Whether `v` holds values nested more than `max` levels below it (walked without recursion,
/// and no further than that).
fn nested_deeper_than(v: &Value, max: usize) -> bool {
    let mut todo = vec![(v, 0usize)];
    while let Some((v, depth)) = todo.pop() {
        let children: Box<dyn Iterator<Item = &Value>> = match v {
            Value::Tuple(items) | Value::List(items) => Box::new(items.iter()),
            Value::Dict(items) => Box::new(items.iter().flat_map(|(k, v)| [k, v])),
            _ => continue,
        };
        for c in children {
            if depth + 1 > max {
                return true;
            }
            todo.push((c, depth + 1));
        }
    }
    false
}

/// Read a whole pickle (protocols 2 to 5) into a [`Value`]. Memory stays within a small
/// multiple of `data`'s size, whatever the bytes say.
pub fn parse(data: &[u8]) -> Result<Value, PickleError> {
    let copy_budget = 4 * data.len() + 4096;
    Machine {
        data,
        pos: 0,
        op_at: 0,
        stack: Vec::new(),
        memo: Default::default(),
        copy_budget,
        too_deep: None,
    }
    .run()
}

impl<'a> Machine<'a> {
    fn err(&self, what: impl Into<String>) -> PickleError {
        PickleError { at: self.op_at, what: what.into() }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(self.err("pickle ends in the middle of an opcode (file truncated?)"));
        };
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn line(&mut self) -> Result<String, PickleError> {
        let rest = &self.data[self.pos..];
        let Some(n) = rest.iter().position(|&b| b == b'\n') else {
            return Err(self.err("unterminated text line"));
        };
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }

    fn utf8(&mut self, n: usize) -> Result<Value, PickleError> {
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map(Value::Str).map_err(|_| self.err("string is not UTF-8"))
    }

    /// Every value the machine builds comes here (or into the top container, see
    /// [`Self::nest_into_top`]), so no value on the stack nests deeper than [`MAX_NESTING`].
    fn push(&mut self, v: Value) {
        if nested_deeper_than(&v, MAX_NESTING) {
            self.too_deep.get_or_insert(self.op_at);
            return;
        }
        self.stack.push(Slot::Val(v));
    }

    /// Items about to go into the top container: one level deeper than they are.
    fn nest_into_top(&mut self, items: &[Value]) -> Result<(), PickleError> {
        if items.iter().any(|v| nested_deeper_than(v, MAX_NESTING - 1)) {
            return Err(self.err(format!(
                "values nest more than {MAX_NESTING} levels deep (a checkpoint nests a few)"
            )));
        }
        Ok(())
    }

    fn pop(&mut self) -> Result<Value, PickleError> {
        match self.stack.pop() {
            Some(Slot::Val(v)) => Ok(v),
            Some(Slot::Mark) => Err(self.err("unexpected MARK on the stack")),
            None => Err(self.err("stack underflow")),
        }
    }

    fn top(&mut self) -> Result<&mut Value, PickleError> {
        let at = self.op_at;
        match self.stack.last_mut() {
            Some(Slot::Val(v)) => Ok(v),
            _ => Err(PickleError { at, what: "expected a value on the stack".into() }),
        }
    }

    /// Pop everything down to the last MARK.
    fn pop_mark(&mut self) -> Result<Vec<Value>, PickleError> {
        let mut items = Vec::new();
        loop {
            match self.stack.pop() {
                Some(Slot::Mark) => break,
                Some(Slot::Val(v)) => items.push(v),
                None => return Err(self.err("MARK missing")),
            }
        }
        items.reverse();
        Ok(items)
    }

    /// Pay for copying a value of weight `w` before making the copy.
    fn charge(&mut self, w: usize) -> Result<(), PickleError> {
        self.copy_budget = self.copy_budget.checked_sub(w).ok_or_else(|| {
            self.err("the pickle copies values beyond 4x its own size (a memo or DUP bomb?)")
        })?;
        Ok(())
    }

    fn memo_get(&mut self, key: u32) -> Result<Value, PickleError> {
        let w = self
            .memo
            .get(&key)
            .map(Value::weight)
            .ok_or_else(|| self.err(format!("memo key {key} not defined")))?;
        self.charge(w)?;
        Ok(self.memo[&key].clone())
    }

    fn memo_put(&mut self, key: u32) -> Result<(), PickleError> {
        let w = match self.stack.last() {
            Some(Slot::Val(v)) => v.weight(),
            _ => return Err(self.err("nothing to memoize")),
        };
        self.charge(w)?;
        if let Some(Slot::Val(v)) = self.stack.last() {
            let v = v.clone();
            self.memo.insert(key, v);
        }
        Ok(())
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        self.nest_into_top(&items)?;
        if !items.len().is_multiple_of(2) {
            return Err(self.err("odd number of items for SETITEMS"));
        }
        let err = self.err("SETITEMS on something that is not a dict");
        match self.top()? {
            Value::Dict(d) => {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
                Ok(())
            }
            // Items set on an inert object are dropped with it.
            Value::Opaque(_) => Ok(()),
            _ => Err(err),
        }
    }

    fn append(&mut self, items: Vec<Value>) -> Result<(), PickleError> {
        self.nest_into_top(&items)?;
        let err = self.err("APPEND on something that is not a list");
        match self.top()? {
            Value::List(l) => {
                l.extend(items);
                Ok(())
            }
            Value::Opaque(_) => Ok(()),
            _ => Err(err),
        }
    }

    fn run(mut self) -> Result<Value, PickleError> {
        loop {
            if let Some(at) = self.too_deep {
                return Err(PickleError { at, what: format!("values nest more than {MAX_NESTING} levels deep (a checkpoint nests a few)") });
            }
            self.op_at = self.pos;
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if !(2..=5).contains(&proto) {
                        return Err(self.err(format!("pickle protocol {proto} is not supported")));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a size hint only.
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Slot::Mark),
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(v.into()))
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(v.into()))
                }
                b'M' => {
                    let b = self.take(2)?;
                    self.push(Value::Int(u16::from_le_bytes([b[0], b[1]]).into()))
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    if n > 8 {
                        return Err(self.err("integer wider than 64 bits"));
                    }
                    let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) { 0xff } else { 0 };
                    let mut a = [fill; 8];
                    a[..n].copy_from_slice(b);
                    self.push(Value::Int(i64::from_le_bytes(a)))
                }
                b'G' => {
                    let b = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.push(Value::Float(f64::from_be_bytes(a)))
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                0x8d => {
                    let n = self.u64()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v)
                }
                b'T' | b'B' => {
                    let n = self.u32()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(if op == b'T' {
                        Value::Str(String::from_utf8_lossy(&b).into())
                    } else {
                        Value::Bytes(b)
                    })
                }
                b'U' | b'C' => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?.to_vec();
                    self.push(if op == b'U' {
                        Value::Str(String::from_utf8_lossy(&b).into())
                    } else {
                        Value::Bytes(b)
                    })
                }
                b'}' => self.push(Value::Dict(Vec::new())),
                b']' => self.push(Value::List(Vec::new())),
                b')' => self.push(Value::Tuple(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = (0..n).map(|_| self.pop()).collect::<Result<Vec<_>, _>>()?;
                    items.reverse();
                    self.push(Value::Tuple(items))
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items))
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Dict(Vec::new()));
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
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?
                }
                b'q' => {
                    let k = self.u8()?.into();
                    self.memo_put(k)?
                }
                b'r' => {
                    let k = self.u32()?;
                    self.memo_put(k)?
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    self.memo_put(k)?
                }
                b'h' => {
                    let k = self.u8()?.into();
                    let v = self.memo_get(k)?;
                    self.push(v)
                }
                b'j' => {
                    let k = self.u32()?;
                    let v = self.memo_get(k)?;
                    self.push(v)
                }
                b'0' => {
                    self.stack.pop().ok_or_else(|| self.err("stack underflow"))?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let w = self.top()?.weight();
                    self.charge(w)?;
                    let v = self.top()?.clone();
                    self.push(v)
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Value::Global(format!("{module}.{name}")))
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Value::Str(m), Value::Str(n)) => {
                            self.push(Value::Global(format!("{m}.{n}")))
                        }
                        _ => return Err(self.err("STACK_GLOBAL needs two strings")),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let storage = self.persistent_load(pid)?;
                    self.push(storage)
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let v = self.reduce(callable, args)?;
                    self.push(v)
                }
                0x81 => {
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    self.push(Value::Opaque(global_name(&cls)))
                }
                b'b' => {
                    // BUILD sets state on the object below; dicts and inert objects keep none
                    // that a checkpoint reader needs (OrderedDict's `_metadata`, for one).
                    self.pop()?;
                    self.top()?;
                }
                _ => return Err(self.err(format!("pickle opcode 0x{op:02x} is not supported"))),
            }
        }
    }

    /// torch's persistent ids: `('storage', <StorageClass>, key, location, numel)`.
    fn persistent_load(&self, pid: Value) -> Result<Value, PickleError> {
        let Value::Tuple(items) = pid else {
            return Err(self.err(format!("persistent id is a {}, expected a tuple", pid.kind())));
        };
        match items.as_slice() {
            [Value::Str(tag), Value::Global(class), Value::Str(key), _location, _numel]
                if tag == "storage" =>
            {
                let short = class.rsplit('.').next().unwrap_or(class);
                let dtype = StorageDtype::from_class(short)
                    .ok_or_else(|| self.err(format!("storage type {class} is not supported")))?;
                Ok(Value::Storage { key: key.clone(), dtype })
            }
            _ => Err(self.err("persistent id is not a torch storage reference")),
        }
    }

    fn reduce(&self, callable: Value, args: Value) -> Result<Value, PickleError> {
        let name = global_name(&callable);
        let Value::Tuple(args) = args else {
            return Err(
                self.err(format!("arguments to {name} are a {}, expected a tuple", args.kind()))
            );
        };
        match name.as_str() {
            "collections.OrderedDict" if args.is_empty() => Ok(Value::Dict(Vec::new())),
            "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor" => {
                self.rebuild_tensor(&args)
            }
            "torch._utils._rebuild_parameter" | "torch._utils._rebuild_parameter_with_state" => {
                match args.into_iter().next() {
                    Some(t @ Value::Tensor(_)) => Ok(t),
                    _ => Err(self.err("_rebuild_parameter without a tensor")),
                }
            }
            _ => Ok(Value::Opaque(name)),
        }
    }

    fn rebuild_tensor(&self, args: &[Value]) -> Result<Value, PickleError> {
        let (
            Some(Value::Storage { key, dtype }),
            Some(Value::Int(offset)),
            Some(Value::Tuple(size)),
            Some(Value::Tuple(stride)),
        ) = (args.first(), args.get(1), args.get(2), args.get(3))
        else {
            return Err(self
                .err("_rebuild_tensor_v2 arguments are not (storage, offset, size, stride, ...)"));
        };
        let dims = |t: &[Value]| -> Result<Vec<usize>, PickleError> {
            t.iter()
                .map(|v| match v {
                    Value::Int(i) if *i >= 0 => Ok(*i as usize),
                    _ => Err(self.err("tensor size or stride is not a non-negative int")),
                })
                .collect()
        };
        let offset = usize::try_from(*offset).map_err(|_| self.err("negative storage offset"))?;
        let (shape, stride) = (dims(size)?, dims(stride)?);
        if shape.len() != stride.len() {
            return Err(self.err("tensor size and stride differ in length"));
        }
        Ok(Value::Tensor(TensorRef {
            storage_key: key.clone(),
            dtype: *dtype,
            offset,
            shape,
            stride,
        }))
    }
}

fn global_name(v: &Value) -> String {
    match v {
        Value::Global(g) | Value::Opaque(g) => g.clone(),
        other => other.kind(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nests_too_deep_to_drop_are_refused_at_once() {
        // 200,000 nested one-tuples: parsing them is quick, dropping them recursed until the
        // stack overflowed (SIGABRT in `mcr convert`).
        let mut tuples = b"\x80\x02N".to_vec();
        tuples.extend(std::iter::repeat_n(0x85u8, 200_000));
        tuples.push(b'.');
        // 100,000 lists, each appended into the one below it.
        let mut lists = b"\x80\x02".to_vec();
        lists.extend(std::iter::repeat_n(b']', 100_000));
        lists.extend(std::iter::repeat_n(b'a', 99_999));
        lists.push(b'.');
        for (name, bytes) in [("tuples", tuples), ("lists", lists)] {
            let started = std::time::Instant::now();
            let e = parse(&bytes).expect_err(name);
            assert!(e.to_string().contains("nest more than 64 levels"), "{name}: {e}");
            assert!(
                started.elapsed() < std::time::Duration::from_secs(5),
                "{name}: {:?}",
                started.elapsed()
            );
        }
        // A checkpoint's own depth passes.
        let mut shallow = b"\x80\x02N".to_vec();
        shallow.extend(std::iter::repeat_n(0x85u8, 60));
        shallow.push(b'.');
        assert!(parse(&shallow).is_ok());
    }

    // Bytes from CPython 3.11: pickle.dumps(collections.OrderedDict(a=1, b=(2.5, 'x')), protocol=2)
    const ORDERED_DICT: &[u8] = b"\x80\x02ccollections\nOrderedDict\nq\x00)Rq\x01(X\x01\x00\x00\x00aq\x02K\x01X\x01\x00\x00\x00bq\x03G@\x04\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x04\x86q\x05u}q\x06b.";

    #[test]
    fn reads_an_ordered_dict() {
        let v = parse(ORDERED_DICT).expect("valid pickle");
        assert_eq!(v.get("a"), Some(&Value::Int(1)));
        assert_eq!(
            v.get("b"),
            Some(&Value::Tuple(vec![Value::Float(2.5), Value::Str("x".into())]))
        );
    }

    #[test]
    fn unknown_globals_are_never_called() {
        // pickle.dumps of an object whose __reduce__ returns (os.system, ('echo pwned',)).
        let evil = b"\x80\x02cposix\nsystem\nq\x00X\n\x00\x00\x00echo pwnedq\x01\x85q\x02Rq\x03.";
        assert_eq!(parse(evil), Ok(Value::Opaque("posix.system".into())));
    }

    #[test]
    fn truncation_is_an_error_not_a_panic() {
        for cut in 0..ORDERED_DICT.len() - 1 {
            assert!(parse(&ORDERED_DICT[..cut]).is_err(), "cut at {cut}");
        }
    }
}
