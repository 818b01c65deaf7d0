//! One cohesive algorithm, kept in one file past 600 lines: the pickle virtual machine, whose
//! stream reads, opcode loop and allowlisted calls all act on one `Vm` (stack, memo, marks).
//!
//! The pickle opcodes (protocols 2 to 5; text opcodes only where torch or a hostile file
//! uses them): one loop over the stream, every read bounds-checked, every global looked up in
//! the allowlist, every allowlisted callable interpreted in Rust.

use std::collections::HashMap;
use std::rc::Rc;

use super::{make_tuple, Arena, Dict, Global, Object, Value};
use crate::error::{Error, Result};
use crate::tensor::TensorDecl;

/// Resolves a persistent id (`BINPERSID`) to a value: `(pid, byte offset) -> value`.
pub type PersistentLoad<'a> = dyn FnMut(&Value, usize) -> Result<Value> + 'a;

/// Runs one pickle from `data[start..]` to its STOP; returns the value and the offset after STOP.
/// `stream` names the stream in errors (`archive/data.pkl`, `legacy object pickle`).
pub fn load(
    data: &[u8],
    start: usize,
    stream: &str,
    arena: &mut Arena,
    persistent: &mut PersistentLoad<'_>,
) -> Result<(Value, usize)> {
    let mut vm = Vm {
        data,
        pos: start,
        at: start,
        stream,
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        arena,
        persistent,
    };
    let v = vm.run()?;
    Ok((v, vm.pos))
}

struct Vm<'d, 'a, 'p> {
    data: &'d [u8],
    pos: usize,
    /// Offset of the opcode being executed.
    at: usize,
    stream: &'a str,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    arena: &'a mut Arena,
    persistent: &'a mut PersistentLoad<'p>,
}

impl Vm<'_, '_, '_> {
    fn err(&self, what: impl Into<String>) -> Error {
        Error::Pickle {
            stream: self.stream.to_string(),
            offset: self.at,
            what: what.into(),
        }
    }

    fn read(&mut self, n: usize) -> Result<&[u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| {
                self.err(format!(
                    "needs {n} bytes at byte {}, but the stream ends at {} (truncated?)",
                    self.pos,
                    self.data.len()
                ))
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8> {
        Ok(self.read(1)?[0])
    }

    fn u16(&mut self) -> Result<u16> {
        let b = self.read(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32> {
        let b = self.read(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64> {
        let b = self.read(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    fn len_u64(&mut self) -> Result<usize> {
        let n = self.u64()?;
        usize::try_from(n).map_err(|_| self.err(format!("length {n} is too large")))
    }

    /// A text line without its newline (GLOBAL, INST, PUT, GET).
    fn line(&mut self) -> Result<String> {
        let rest = &self.data[self.pos.min(self.data.len())..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| self.err("text argument without a newline (truncated?)"))?;
        let s = String::from_utf8_lossy(&rest[..n]).into_owned();
        self.pos += n + 1;
        Ok(s)
    }

    fn utf8(&mut self, n: usize) -> Result<Value> {
        let b = self.read(n)?;
        match std::str::from_utf8(b) {
            Ok(s) => Ok(Value::Str(Rc::from(s))),
            Err(e) => Err(self.err(format!("string is not UTF-8: {e}"))),
        }
    }

    fn bytes(&mut self, n: usize) -> Result<Value> {
        Ok(Value::Bytes(Rc::from(self.read(n)?)))
    }

    fn long(&mut self, n: usize) -> Result<Value> {
        let b = self.read(n)?;
        if n == 0 {
            return Ok(Value::Int(0));
        }
        if n <= 8 {
            let fill = if b[n - 1] & 0x80 != 0 { 0xFF } else { 0 };
            let mut a = [fill; 8];
            a[..n].copy_from_slice(b);
            return Ok(Value::Int(i64::from_le_bytes(a)));
        }
        Ok(Value::BigInt(Rc::from(b)))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(v);
    }

    fn pop(&mut self) -> Result<Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow"));
        }
        self.stack.pop().ok_or_else(|| self.err("stack underflow"))
    }

    fn top(&self) -> Result<&Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(self.err("stack underflow"));
        }
        self.stack.last().ok_or_else(|| self.err("stack underflow"))
    }

    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| self.err("no MARK on the stack"))?;
        Ok(self.stack.split_off(m))
    }

    fn tuple(&self, items: Vec<Value>) -> Result<Value> {
        make_tuple(items).map_err(|e| self.err(e))
    }

    fn global(&self, module: &str, name: &str) -> Result<Global> {
        Global::lookup(module, name).ok_or_else(|| Error::ForbiddenGlobal {
            module: module.to_string(),
            name: name.to_string(),
            stream: self.stream.to_string(),
            offset: self.at,
        })
    }

    fn memo_get(&self, i: u32) -> Result<Value> {
        self.memo
            .get(&i)
            .cloned()
            .ok_or_else(|| self.err(format!("memo entry {i} was never stored")))
    }

    fn memo_put(&mut self, i: u32) -> Result<()> {
        let v = self.top()?.clone();
        self.memo.insert(i, v);
        Ok(())
    }

    fn run(&mut self) -> Result<Value> {
        loop {
            self.at = self.pos;
            let op = self.u8()?;
            match op {
                // PROTO
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(self.err(format!("unknown pickle protocol {v}")));
                    }
                }
                // FRAME: a length prefix only; opcodes inside run as usual.
                0x95 => {
                    let n = self.u64()?;
                    if n > (self.data.len() - self.pos) as u64 {
                        return Err(self.err(format!(
                            "frame of {n} bytes runs past the end of the stream"
                        )));
                    }
                }
                // STOP
                b'.' => {
                    let v = self.pop()?;
                    return Ok(v);
                }
                b'(' => self.marks.push(self.stack.len()),
                // POP (a MARK on top is discarded, as CPython does)
                b'0' => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        self.marks.pop();
                    } else {
                        self.pop()?;
                    }
                }
                // POP_MARK
                b'1' => {
                    self.pop_mark()?;
                }
                // DUP
                b'2' => {
                    let v = self.top()?.clone();
                    self.push(v);
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                // BININT, BININT1, BININT2
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(i64::from(v)));
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Value::Int(i64::from(v)));
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Value::Int(i64::from(v)));
                }
                // LONG1, LONG4
                0x8a => {
                    let n = self.u8()? as usize;
                    let v = self.long(n)?;
                    self.push(v);
                }
                0x8b => {
                    let n = self.u32()? as usize;
                    let v = self.long(n)?;
                    self.push(v);
                }
                // BINFLOAT (big-endian)
                b'G' => {
                    let b = self.read(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    self.push(Value::Float(f64::from_be_bytes(a)));
                }
                // BINUNICODE, SHORT_BINUNICODE, BINUNICODE8
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v);
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.utf8(n)?;
                    self.push(v);
                }
                0x8d => {
                    let n = self.len_u64()?;
                    let v = self.utf8(n)?;
                    self.push(v);
                }
                // BINSTRING, SHORT_BINSTRING (Python 2 str): decoded leniently.
                b'T' => {
                    let n = self.u32()? as usize;
                    let b = self.read(n)?;
                    let s = String::from_utf8_lossy(b).into_owned();
                    self.push(Value::Str(Rc::from(s)));
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let b = self.read(n)?;
                    let s = String::from_utf8_lossy(b).into_owned();
                    self.push(Value::Str(Rc::from(s)));
                }
                // BINBYTES, SHORT_BINBYTES, BINBYTES8, BYTEARRAY8
                b'B' => {
                    let n = self.u32()? as usize;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                0x8e | 0x96 => {
                    let n = self.len_u64()?;
                    let v = self.bytes(n)?;
                    self.push(v);
                }
                // EMPTY_TUPLE, TUPLE1..3, TUPLE
                b')' => {
                    let t = self.tuple(Vec::new())?;
                    self.push(t);
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let floor = self.marks.last().copied().unwrap_or(0);
                    if self.stack.len() < floor + n {
                        return Err(self.err("stack underflow"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    let t = self.tuple(items)?;
                    self.push(t);
                }
                b't' => {
                    let items = self.pop_mark()?;
                    let t = self.tuple(items)?;
                    self.push(t);
                }
                // EMPTY_LIST, LIST
                b']' => {
                    let v = self.arena.push(Object::List(Vec::new()));
                    self.push(v);
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    let v = self.arena.push(Object::List(items));
                    self.push(v);
                }
                // EMPTY_DICT, DICT
                b'}' => {
                    let v = self.arena.push(Object::Dict(Dict::default()));
                    self.push(v);
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let d = self.dict_from(items)?;
                    let v = self.arena.push(Object::Dict(d));
                    self.push(v);
                }
                // EMPTY_SET, FROZENSET
                0x8f => {
                    let v = self.arena.push(Object::Set(Vec::new()));
                    self.push(v);
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    let v = self.arena.push(Object::Set(items));
                    self.push(v);
                }
                // APPEND, APPENDS, ADDITEMS
                b'a' => {
                    let v = self.pop()?;
                    self.extend_list(vec![v], false)?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    self.extend_list(items, false)?;
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    self.extend_list(items, true)?;
                }
                // SETITEM, SETITEMS
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.set_items(vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.set_items(items)?;
                }
                // Memo: PUT, BINPUT, LONG_BINPUT, MEMOIZE, GET, BINGET, LONG_BINGET
                b'p' => {
                    let l = self.line()?;
                    let i = l
                        .trim()
                        .parse::<u32>()
                        .map_err(|_| self.err(format!("bad PUT index {l:?}")))?;
                    self.memo_put(i)?;
                }
                b'q' => {
                    let i = u32::from(self.u8()?);
                    self.memo_put(i)?;
                }
                b'r' => {
                    let i = self.u32()?;
                    self.memo_put(i)?;
                }
                0x94 => {
                    let i = u32::try_from(self.memo.len()).map_err(|_| self.err("memo is full"))?;
                    self.memo_put(i)?;
                }
                b'g' => {
                    let l = self.line()?;
                    let i = l
                        .trim()
                        .parse::<u32>()
                        .map_err(|_| self.err(format!("bad GET index {l:?}")))?;
                    let v = self.memo_get(i)?;
                    self.push(v);
                }
                b'h' => {
                    let i = u32::from(self.u8()?);
                    let v = self.memo_get(i)?;
                    self.push(v);
                }
                b'j' => {
                    let i = self.u32()?;
                    let v = self.memo_get(i)?;
                    self.push(v);
                }
                // GLOBAL, STACK_GLOBAL
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    let g = self.global(&module, &name)?;
                    self.push(Value::Global(g));
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (module.as_str(), name.as_str()) else {
                        return Err(self.err("STACK_GLOBAL needs two strings"));
                    };
                    let g = self.global(m, n)?;
                    self.push(Value::Global(g));
                }
                // INST (protocol 0): name the class, allowed or not, then refuse the opcode.
                b'i' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.global(&module, &name)?;
                    return Err(Error::UnsupportedOpcode {
                        stream: self.stream.to_string(),
                        offset: self.at,
                        opcode: op,
                    });
                }
                // REDUCE
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let v = self.call(&f, &args)?;
                    self.push(v);
                }
                // NEWOBJ, NEWOBJ_EX
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.new_object(&cls, &args)?;
                    self.push(v);
                }
                0x92 => {
                    let kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    if self.arena.dict(&kwargs).is_none_or(|d| !d.is_empty()) {
                        return Err(self.err("NEWOBJ_EX with keyword arguments"));
                    }
                    let v = self.new_object(&cls, &args)?;
                    self.push(v);
                }
                // BUILD
                b'b' => {
                    let state = self.pop()?;
                    let target = self.top()?.clone();
                    self.build(&target, state)?;
                }
                // BINPERSID
                b'Q' => {
                    let pid = self.pop()?;
                    let v = (self.persistent)(&pid, self.at)?;
                    self.push(v);
                }
                _ => {
                    return Err(Error::UnsupportedOpcode {
                        stream: self.stream.to_string(),
                        offset: self.at,
                        opcode: op,
                    })
                }
            }
        }
    }

    fn dict_from(&self, items: Vec<Value>) -> Result<Dict> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("odd number of items for a dict"));
        }
        let mut d = Dict::default();
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.insert(k, v);
        }
        Ok(d)
    }

    fn extend_list(&mut self, items: Vec<Value>, set: bool) -> Result<()> {
        let target = self.top()?.clone();
        if let Value::Ref(id) = target {
            match self.arena.get_mut(id) {
                Some(Object::List(l)) if !set => {
                    l.extend(items);
                    return Ok(());
                }
                Some(Object::Set(l)) if set => {
                    l.extend(items);
                    return Ok(());
                }
                _ => {}
            }
        }
        let kind = target.type_name(self.arena);
        Err(self.err(format!("cannot add items to a {kind}")))
    }

    fn set_items(&mut self, items: Vec<Value>) -> Result<()> {
        if !items.len().is_multiple_of(2) {
            return Err(self.err("odd number of items for SETITEMS"));
        }
        let target = self.top()?.clone();
        if let Value::Ref(id) = target {
            if let Some(Object::Dict(d)) = self.arena.get_mut(id) {
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.insert(k, v);
                }
                return Ok(());
            }
        }
        let kind = target.type_name(self.arena);
        Err(self.err(format!("cannot set items on a {kind}")))
    }

    fn build(&mut self, target: &Value, state: Value) -> Result<()> {
        let kind = target.type_name(self.arena);
        if let Value::Ref(id) = target {
            match self.arena.get_mut(*id) {
                Some(Object::Dict(d)) => {
                    d.attrs = Some(state);
                    return Ok(());
                }
                Some(Object::Opaque { state: s, .. }) => {
                    *s = Some(state);
                    return Ok(());
                }
                _ => {}
            }
        }
        Err(self.err(format!("BUILD on a {kind}")))
    }

    fn args<'v>(&self, g: Global, args: &'v Value, counts: &[usize]) -> Result<&'v [Value]> {
        let a = args
            .as_tuple()
            .ok_or_else(|| self.err(format!("{} called without an argument tuple", g.name())))?;
        if !counts.contains(&a.len()) {
            return Err(self.err(format!(
                "{} called with {} arguments (expected {counts:?})",
                g.name(),
                a.len()
            )));
        }
        Ok(a)
    }

    fn int_tuple(&self, g: Global, what: &str, v: &Value) -> Result<Vec<i64>> {
        let bad = || self.err(format!("{}: {what} must be a tuple of ints", g.name()));
        let items = v.as_tuple().ok_or_else(bad)?;
        items.iter().map(|x| x.as_int().ok_or_else(bad)).collect()
    }

    fn items_of(&self, v: &Value) -> Result<Vec<Value>> {
        if let Some(t) = v.as_tuple() {
            return Ok(t.to_vec());
        }
        match v {
            Value::Ref(id) => match self.arena.get(*id) {
                Some(Object::List(l)) | Some(Object::Set(l)) => Ok(l.clone()),
                _ => Err(self.err("expected a list or tuple")),
            },
            _ => Err(self.err("expected a list or tuple")),
        }
    }

    fn rebuild_tensor(&mut self, g: Global, a: &[Value]) -> Result<Value> {
        let Value::Storage(storage) = a[0] else {
            return Err(self.err(format!(
                "{}: first argument is a {}, not a storage",
                g.name(),
                a[0].type_name(self.arena)
            )));
        };
        let offset = a[1]
            .as_int()
            .ok_or_else(|| self.err(format!("{}: storage offset must be an int", g.name())))?;
        let shape = self.int_tuple(g, "size", &a[2])?;
        let stride = self.int_tuple(g, "stride", &a[3])?;
        Ok(self.arena.push(Object::Tensor(TensorDecl {
            storage,
            offset,
            shape,
            stride,
        })))
    }

    /// REDUCE: applies an allowlisted callable, in Rust.
    fn call(&mut self, f: &Value, args: &Value) -> Result<Value> {
        let Value::Global(g) = *f else {
            return Err(self.err(format!(
                "REDUCE on a {}, not a global",
                f.type_name(self.arena)
            )));
        };
        match g {
            Global::OrderedDict => {
                let a = self.args(g, args, &[0, 1])?;
                let mut d = Dict {
                    ordered: true,
                    ..Dict::default()
                };
                if let Some(items) = a.first() {
                    for pair in self.items_of(items)? {
                        match pair.as_tuple() {
                            Some([k, v]) => d.insert(k.clone(), v.clone()),
                            _ => return Err(self.err("OrderedDict item is not a pair")),
                        }
                    }
                }
                Ok(self.arena.push(Object::Dict(d)))
            }
            Global::RebuildTensorV2 => {
                let a = self.args(g, args, &[6, 7])?;
                self.rebuild_tensor(g, a)
            }
            Global::RebuildTensor => {
                let a = self.args(g, args, &[4])?;
                self.rebuild_tensor(g, a)
            }
            Global::RebuildParameter | Global::RebuildParameterWithState => {
                let a = self.args(g, args, &[3, 4])?;
                if self.arena.tensor(&a[0]).is_none() {
                    return Err(self.err(format!("{}: data is not a tensor", g.name())));
                }
                Ok(a[0].clone())
            }
            Global::RebuildFromTypeV2 => {
                let a = self.args(g, args, &[4])?;
                let inner = match a[0] {
                    Value::Global(
                        i @ (Global::RebuildTensorV2
                        | Global::RebuildTensor
                        | Global::RebuildParameter
                        | Global::RebuildParameterWithState),
                    ) => i,
                    _ => {
                        return Err(self.err(format!("{}: unsupported rebuild function", g.name())))
                    }
                };
                if !matches!(
                    a[1],
                    Value::Global(Global::TensorType | Global::ParameterType)
                ) {
                    return Err(self.err(format!(
                        "{}: only torch.Tensor and Parameter are supported",
                        g.name()
                    )));
                }
                let inner_args = a[2].clone();
                self.call(&Value::Global(inner), &inner_args)
            }
            Global::TorchSize => {
                let a = self.args(g, args, &[1])?;
                let dims = self.int_tuple(g, "size", &a[0])?;
                self.tuple(dims.into_iter().map(Value::Int).collect())
            }
            Global::Set | Global::FrozenSet => {
                let a = self.args(g, args, &[0, 1])?;
                let items = match a.first() {
                    Some(v) => self.items_of(v)?,
                    None => Vec::new(),
                };
                Ok(self.arena.push(Object::Set(items)))
            }
            Global::CodecsEncode => {
                let a = self.args(g, args, &[1, 2])?;
                let text = a[0]
                    .as_str()
                    .ok_or_else(|| self.err("_codecs.encode: first argument must be a str"))?;
                let enc = a.get(1).and_then(Value::as_str).unwrap_or("utf-8");
                let bytes: Vec<u8> = match enc.to_ascii_lowercase().as_str() {
                    "latin1" | "latin-1" | "iso-8859-1" | "iso8859-1" => text
                        .chars()
                        .map(|c| u8::try_from(u32::from(c)).ok())
                        .collect::<Option<_>>()
                        .ok_or_else(|| self.err("_codecs.encode: character outside latin-1"))?,
                    "utf-8" | "utf8" => text.as_bytes().to_vec(),
                    other => {
                        return Err(self.err(format!("_codecs.encode: encoding {other:?}")));
                    }
                };
                Ok(Value::Bytes(Rc::from(bytes)))
            }
            Global::NumpyScalar | Global::NumpyDtype | Global::NumpyReconstruct => {
                let a = args
                    .as_tuple()
                    .ok_or_else(|| self.err(format!("{} without arguments", g.name())))?;
                Ok(self.arena.push(Object::Opaque {
                    class: g,
                    args: a.to_vec(),
                    state: None,
                }))
            }
            Global::TensorType
            | Global::ParameterType
            | Global::Storage(_)
            | Global::NumpyNdarray => Err(self.err(format!(
                "{} is not callable in a tensor checkpoint",
                g.name()
            ))),
        }
    }

    /// NEWOBJ: `cls.__new__(cls, *args)` for the allowlisted classes.
    fn new_object(&mut self, cls: &Value, args: &Value) -> Result<Value> {
        match cls {
            Value::Global(Global::OrderedDict | Global::Set | Global::FrozenSet) => {
                self.call(cls, args)
            }
            Value::Global(g) => Err(self.err(format!("NEWOBJ of {}", g.name()))),
            other => Err(self.err(format!(
                "NEWOBJ on a {}, not a class",
                other.type_name(self.arena)
            ))),
        }
    }
}
