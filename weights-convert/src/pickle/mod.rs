//! A pickle virtual machine that knows only what a tensor checkpoint needs (protocols 2 to 5
//! as `torch.save` writes them, FRAME included) and never executes anything.
//!
//! Globals come from a fixed allowlist ([`Global`]); any other name, whatever the opcode that
//! brings it (GLOBAL, STACK_GLOBAL, INST), is refused with
//! [`Error::ForbiddenGlobal`](crate::Error::ForbiddenGlobal) naming it.
//! The allowed callables are interpreted here, in Rust: `OrderedDict()` makes a dictionary,
//! `_rebuild_tensor_v2(...)` records a [`TensorDecl`], numpy scalars stay inert data.
//!
//! Mutable containers (lists, dicts, sets) and objects live in an [`Arena`] and are shared by
//! reference as in Python, so a memoised dict filled later is seen filled through every
//! reference. Strings, bytes and tuples are reference counted, so BINGET and DUP cost O(1)
//! whatever their size. Every read is bounds-checked against the stream; tuple nesting is
//! limited so that no recursion (drop, hashing) can exhaust the stack.
//!
//! This file holds the values, the allowlist and the arena; `vm.rs` runs the opcodes.

use std::collections::HashMap;
use std::rc::Rc;

use crate::tensor::{DType, TensorDecl};

/// Tuples nested deeper than this are refused (torch writes a depth of 3 or 4).
pub const MAX_NESTING: u32 = 256;

/// Index of an object in the [`Arena`].
pub type ObjId = usize;

/// A value on the pickle stack.
#[derive(Debug, Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer wider than 64 bits, as LONG1/LONG4 store it: little-endian two's complement.
    BigInt(Rc<[u8]>),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Rc<Tuple>),
    /// A mutable container or object in the arena.
    Ref(ObjId),
    /// An allowlisted global, not applied.
    Global(Global),
    /// A storage, as the persistent-load hook resolved it (an index into its table).
    Storage(usize),
}

/// An immutable tuple and its nesting depth.
#[derive(Debug)]
pub struct Tuple {
    pub items: Vec<Value>,
    depth: u32,
}

impl Value {
    /// The integer, when this is one that fits 64 bits (bools count, as in Python).
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(v) => Some(*v),
            Value::Bool(b) => Some(i64::from(*b)),
            _ => None,
        }
    }

    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    pub fn as_tuple(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(t) => Some(&t.items),
            _ => None,
        }
    }

    fn depth(&self) -> u32 {
        match self {
            Value::Tuple(t) => t.depth,
            _ => 0,
        }
    }

    /// A short description of the value's type, for messages.
    pub fn type_name(&self, arena: &Arena) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) | Value::BigInt(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Tuple(_) => "tuple",
            Value::Global(_) => "global",
            Value::Storage(_) => "storage",
            Value::Ref(id) => match arena.get(*id) {
                Some(Object::List(_)) => "list",
                Some(Object::Dict(d)) if d.ordered => "OrderedDict",
                Some(Object::Dict(_)) => "dict",
                Some(Object::Set(_)) => "set",
                Some(Object::Tensor(_)) => "tensor",
                Some(Object::Opaque { .. }) => "object",
                None => "?",
            },
        }
    }
}

/// Builds a tuple, refusing nesting past [`MAX_NESTING`].
fn make_tuple(items: Vec<Value>) -> std::result::Result<Value, String> {
    let depth = 1 + items.iter().map(Value::depth).max().unwrap_or(0);
    if depth > MAX_NESTING {
        return Err(format!("tuples nested more than {MAX_NESTING} deep"));
    }
    Ok(Value::Tuple(Rc::new(Tuple { items, depth })))
}

/// The globals a tensor checkpoint needs; nothing else can be named.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Global {
    /// `collections.OrderedDict`
    OrderedDict,
    /// `torch._utils._rebuild_tensor_v2`
    RebuildTensorV2,
    /// `torch._utils._rebuild_tensor` (older torch)
    RebuildTensor,
    /// `torch._utils._rebuild_parameter`
    RebuildParameter,
    /// `torch._utils._rebuild_parameter_with_state`
    RebuildParameterWithState,
    /// `torch._tensor._rebuild_from_type_v2` (tensors carrying Python attributes)
    RebuildFromTypeV2,
    /// `torch.Tensor` (only as the type argument of `_rebuild_from_type_v2`)
    TensorType,
    /// `torch.nn.parameter.Parameter` (idem)
    ParameterType,
    /// `torch.Size`
    TorchSize,
    /// `torch.FloatStorage`, `torch.HalfStorage`, ... (only inside persistent ids)
    Storage(DType),
    /// `builtins.set`
    Set,
    /// `builtins.frozenset`
    FrozenSet,
    /// `_codecs.encode` (how protocol 2 pickles `bytes`; latin-1 and utf-8 only)
    CodecsEncode,
    /// `numpy.core.multiarray.scalar` (metadata such as a best score; kept inert)
    NumpyScalar,
    /// `numpy.dtype` (inert)
    NumpyDtype,
    /// `numpy.core.multiarray._reconstruct` (inert)
    NumpyReconstruct,
    /// `numpy.ndarray` (only as an argument of `_reconstruct`)
    NumpyNdarray,
}

impl Global {
    /// The allowlist.
    pub fn lookup(module: &str, name: &str) -> Option<Global> {
        let numpy_core = matches!(module, "numpy.core.multiarray" | "numpy._core.multiarray");
        Some(match (module, name) {
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_tensor") => Global::RebuildTensor,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch._utils", "_rebuild_parameter_with_state") => Global::RebuildParameterWithState,
            ("torch._tensor", "_rebuild_from_type_v2") => Global::RebuildFromTypeV2,
            ("torch", "Tensor") => Global::TensorType,
            ("torch.nn.parameter", "Parameter") => Global::ParameterType,
            ("torch", "Size") => Global::TorchSize,
            ("torch", n) => Global::Storage(DType::from_storage_class(n)?),
            ("builtins" | "__builtin__", "set") => Global::Set,
            ("builtins" | "__builtin__", "frozenset") => Global::FrozenSet,
            ("_codecs", "encode") => Global::CodecsEncode,
            (_, "scalar") if numpy_core => Global::NumpyScalar,
            (_, "_reconstruct") if numpy_core => Global::NumpyReconstruct,
            ("numpy", "dtype") => Global::NumpyDtype,
            ("numpy", "ndarray") => Global::NumpyNdarray,
            _ => return None,
        })
    }

    /// The Python name, for messages.
    pub fn name(self) -> &'static str {
        match self {
            Global::OrderedDict => "collections.OrderedDict",
            Global::RebuildTensorV2 => "torch._utils._rebuild_tensor_v2",
            Global::RebuildTensor => "torch._utils._rebuild_tensor",
            Global::RebuildParameter => "torch._utils._rebuild_parameter",
            Global::RebuildParameterWithState => "torch._utils._rebuild_parameter_with_state",
            Global::RebuildFromTypeV2 => "torch._tensor._rebuild_from_type_v2",
            Global::TensorType => "torch.Tensor",
            Global::ParameterType => "torch.nn.parameter.Parameter",
            Global::TorchSize => "torch.Size",
            Global::Storage(_) => "torch.<type>Storage",
            Global::Set => "builtins.set",
            Global::FrozenSet => "builtins.frozenset",
            Global::CodecsEncode => "_codecs.encode",
            Global::NumpyScalar => "numpy.core.multiarray.scalar",
            Global::NumpyDtype => "numpy.dtype",
            Global::NumpyReconstruct => "numpy.core.multiarray._reconstruct",
            Global::NumpyNdarray => "numpy.ndarray",
        }
    }
}

/// A hashable image of a dictionary key (identity for arena objects, as Python hashes them).
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
enum HashKey {
    None,
    Int(i64),
    Big(Rc<[u8]>),
    Float(u64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Tuple(Vec<HashKey>),
    Ref(ObjId),
    Global(Global),
    Storage(usize),
}

fn hash_key(v: &Value) -> HashKey {
    match v {
        Value::None => HashKey::None,
        Value::Bool(b) => HashKey::Int(i64::from(*b)),
        Value::Int(i) => HashKey::Int(*i),
        Value::BigInt(b) => HashKey::Big(b.clone()),
        Value::Float(f) => HashKey::Float(f.to_bits()),
        Value::Str(s) => HashKey::Str(s.clone()),
        Value::Bytes(b) => HashKey::Bytes(b.clone()),
        // Depth is bounded by MAX_NESTING.
        Value::Tuple(t) => HashKey::Tuple(t.items.iter().map(hash_key).collect()),
        Value::Ref(id) => HashKey::Ref(*id),
        Value::Global(g) => HashKey::Global(*g),
        Value::Storage(s) => HashKey::Storage(*s),
    }
}

/// An insertion-ordered dictionary.
#[derive(Debug, Default)]
pub struct Dict {
    entries: Vec<(Value, Value)>,
    index: HashMap<HashKey, usize>,
    /// Made by `collections.OrderedDict`.
    pub ordered: bool,
    /// State set by BUILD (an OrderedDict's `_metadata`, ...), kept apart from the items.
    pub attrs: Option<Value>,
}

impl Dict {
    pub fn insert(&mut self, key: Value, value: Value) {
        let h = hash_key(&key);
        match self.index.get(&h) {
            Some(&i) => self.entries[i].1 = value,
            None => {
                self.index.insert(h, self.entries.len());
                self.entries.push((key, value));
            }
        }
    }

    pub fn entries(&self) -> &[(Value, Value)] {
        &self.entries
    }

    /// The value under a string key.
    pub fn get_str(&self, key: &str) -> Option<&Value> {
        self.index
            .get(&HashKey::Str(Rc::from(key)))
            .map(|&i| &self.entries[i].1)
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// A mutable container or an object built by an allowlisted global.
#[derive(Debug)]
pub enum Object {
    List(Vec<Value>),
    Dict(Dict),
    Set(Vec<Value>),
    Tensor(TensorDecl),
    /// Inert data (numpy scalars, dtypes, arrays): recorded, never interpreted.
    Opaque {
        class: Global,
        args: Vec<Value>,
        state: Option<Value>,
    },
}

/// Every object the unpickler built, addressed by [`ObjId`].
#[derive(Debug, Default)]
pub struct Arena {
    objects: Vec<Object>,
}

impl Arena {
    pub fn get(&self, id: ObjId) -> Option<&Object> {
        self.objects.get(id)
    }

    fn get_mut(&mut self, id: ObjId) -> Option<&mut Object> {
        self.objects.get_mut(id)
    }

    fn push(&mut self, o: Object) -> Value {
        self.objects.push(o);
        Value::Ref(self.objects.len() - 1)
    }

    /// The dictionary a value refers to, if it is one.
    pub fn dict(&self, v: &Value) -> Option<&Dict> {
        match v {
            Value::Ref(id) => match self.get(*id) {
                Some(Object::Dict(d)) => Some(d),
                _ => None,
            },
            _ => None,
        }
    }

    /// The tensor a value refers to, if it is one.
    pub fn tensor(&self, v: &Value) -> Option<&TensorDecl> {
        match v {
            Value::Ref(id) => match self.get(*id) {
                Some(Object::Tensor(t)) => Some(t),
                _ => None,
            },
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests;
mod vm;

pub use vm::{load, PersistentLoad};
