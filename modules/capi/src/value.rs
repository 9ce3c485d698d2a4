//! `tca_value`: a small typed value tree that converts to and from the crate's
//! `serde_json::Value` (what the codec and the module speak).

use std::os::raw::c_char;
use std::sync::{Mutex, OnceLock};

use serde_json::{Map, Number, Value};
use tca::Nums;

use crate::error::Fail;

/// The type of a value (tca_value_type).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum tca_type {
    TCA_NULL = 0,
    TCA_BOOL = 1,
    /// A signed integer (int64_t).
    TCA_INT = 2,
    /// An unsigned integer above INT64_MAX (uint64_t).
    TCA_UINT = 3,
    TCA_DOUBLE = 4,
    TCA_STRING = 5,
    /// An array: its elements with tca_value_len / tca_value_at; an array of numbers
    /// also reads at once as contiguous memory (tca_value_doubles, tca_value_int32s, ...).
    TCA_ARRAY = 6,
    /// A struct (JSON object): fields by name (tca_value_get) or index.
    TCA_STRUCT = 7,
}

pub(crate) enum Node {
    Null,
    Bool(bool),
    Int(i64),
    UInt(u64),
    Double(f64),
    /// UTF-8 bytes followed by one NUL (not counted in the length).
    Str(Vec<u8>),
    Array(Vec<Box<tca_value>>),
    /// An array of numbers, contiguous.
    Nums(Nums),
    /// Field names NUL-terminated.
    Struct(Vec<(Vec<u8>, Box<tca_value>)>),
}

/// An opaque value: build it with the tca_value_new_* calls, read it with the
/// tca_value_as_* / tca_value_at / tca_value_get / numeric-array readers, free it with
/// tca_value_free.
pub struct tca_value {
    pub(crate) node: Node,
    /// Numeric arrays converted for a reader of another element type (kept until freed).
    cache: Mutex<Vec<Nums>>,
    /// The elements of a `Nums` as values, made on the first tca_value_at.
    elems: OnceLock<Vec<Box<tca_value>>>,
}

impl tca_value {
    pub(crate) fn new(node: Node) -> Box<tca_value> {
        Box::new(tca_value { node, cache: Mutex::new(Vec::new()), elems: OnceLock::new() })
    }

    pub(crate) fn from_json(v: &Value) -> Box<tca_value> {
        tca_value::new(node_of(v))
    }

    pub(crate) fn to_json(&self) -> Result<Value, Fail> {
        Ok(match &self.node {
            Node::Null => Value::Null,
            Node::Bool(b) => Value::Bool(*b),
            Node::Int(i) => Value::from(*i),
            Node::UInt(u) => Value::from(*u),
            Node::Double(d) => Value::Number(finite(*d)?),
            Node::Str(s) => Value::String(String::from_utf8_lossy(&s[..s.len() - 1]).into_owned()),
            Node::Array(items) => Value::Array(items.iter().map(|x| x.to_json()).collect::<Result<_, _>>()?),
            Node::Nums(n) => nums_json(n)?,
            Node::Struct(fields) => {
                let mut m = Map::new();
                for (k, v) in fields {
                    m.insert(String::from_utf8_lossy(&k[..k.len() - 1]).into_owned(), v.to_json()?);
                }
                Value::Object(m)
            }
        })
    }

    /// A deep copy (non-finite doubles included, which a JSON round trip would refuse).
    pub(crate) fn deep_clone(&self) -> Box<tca_value> {
        tca_value::new(match &self.node {
            Node::Null => Node::Null,
            Node::Bool(b) => Node::Bool(*b),
            Node::Int(i) => Node::Int(*i),
            Node::UInt(u) => Node::UInt(*u),
            Node::Double(d) => Node::Double(*d),
            Node::Str(s) => Node::Str(s.clone()),
            Node::Array(items) => Node::Array(items.iter().map(|x| x.deep_clone()).collect()),
            Node::Nums(n) => Node::Nums(n.clone()),
            Node::Struct(fields) => Node::Struct(fields.iter().map(|(k, v)| (k.clone(), v.deep_clone())).collect()),
        })
    }

    fn kind(&self) -> tca_type {
        match &self.node {
            Node::Null => tca_type::TCA_NULL,
            Node::Bool(_) => tca_type::TCA_BOOL,
            Node::Int(_) => tca_type::TCA_INT,
            Node::UInt(_) => tca_type::TCA_UINT,
            Node::Double(_) => tca_type::TCA_DOUBLE,
            Node::Str(_) => tca_type::TCA_STRING,
            Node::Array(_) | Node::Nums(_) => tca_type::TCA_ARRAY,
            Node::Struct(_) => tca_type::TCA_STRUCT,
        }
    }

    fn touched(&mut self) {
        self.cache.get_mut().map(|c| c.clear()).ok();
        self.elems = OnceLock::new();
    }
}

fn finite(d: f64) -> Result<Number, Fail> {
    Number::from_f64(d).ok_or_else(|| Fail::invalid(format!("a double must be finite to be sent, got {d}")))
}

fn nums_json(n: &Nums) -> Result<Value, Fail> {
    fn ints<T: Copy + Into<Value>>(v: &[T]) -> Value {
        Value::Array(v.iter().map(|x| (*x).into()).collect())
    }
    Ok(match n {
        Nums::I8(v) => ints(v),
        Nums::U8(v) => ints(v),
        Nums::I16(v) => ints(v),
        Nums::U16(v) => ints(v),
        Nums::I32(v) => ints(v),
        Nums::U32(v) => ints(v),
        Nums::I64(v) => ints(v),
        Nums::U64(v) => ints(v),
        Nums::F32(v) => Value::Array(v.iter().map(|x| finite(*x as f64).map(Value::Number)).collect::<Result<_, _>>()?),
        Nums::F64(v) => Value::Array(v.iter().map(|x| finite(*x).map(Value::Number)).collect::<Result<_, _>>()?),
    })
}

fn nul_terminated(s: &str) -> Vec<u8> {
    let mut b = Vec::with_capacity(s.len() + 1);
    b.extend_from_slice(s.as_bytes());
    b.push(0);
    b
}

fn node_of(v: &Value) -> Node {
    match v {
        Value::Null => Node::Null,
        Value::Bool(b) => Node::Bool(*b),
        Value::Number(n) => {
            if let Some(i) = n.as_i64() {
                Node::Int(i)
            } else if let Some(u) = n.as_u64() {
                Node::UInt(u)
            } else {
                Node::Double(n.as_f64().unwrap_or(f64::NAN))
            }
        }
        Value::String(s) => Node::Str(nul_terminated(s)),
        Value::Array(items) => {
            let nums = |a: &[Value]| -> Option<Nums> {
                if a.is_empty() {
                    return None;
                }
                let all = |p: fn(&Number) -> bool| a.iter().all(|x| matches!(x, Value::Number(n) if p(n)));
                if all(Number::is_f64) {
                    Some(Nums::F64(a.iter().filter_map(Value::as_f64).collect()))
                } else if all(Number::is_i64) {
                    Some(Nums::I64(a.iter().filter_map(Value::as_i64).collect()))
                } else {
                    None
                }
            };
            match nums(items) {
                Some(n) => Node::Nums(n),
                None => Node::Array(items.iter().map(tca_value::from_json).collect()),
            }
        }
        Value::Object(m) => Node::Struct(m.iter().map(|(k, v)| (nul_terminated(k), tca_value::from_json(v))).collect()),
    }
}

// ---------------------------------------------------------------------------- numbers

/// A number element type that C reads as contiguous memory.
pub(crate) trait Elem: Copy + 'static {
    fn get(n: &Nums) -> Option<&[Self]>;
    fn wrap(v: Vec<Self>) -> Nums;
    fn from_f64(x: f64) -> Option<Self>;
    fn from_i64(x: i64) -> Option<Self>;
    fn from_u64(x: u64) -> Option<Self>;
}

macro_rules! int_elem {
    ($t:ty, $get:ident, $var:ident) => {
        impl Elem for $t {
            fn get(n: &Nums) -> Option<&[Self]> {
                n.$get()
            }
            fn wrap(v: Vec<Self>) -> Nums {
                Nums::$var(v)
            }
            fn from_f64(x: f64) -> Option<Self> {
                if x.fract() == 0.0 && x >= <$t>::MIN as f64 && x <= <$t>::MAX as f64 {
                    Some(x as $t)
                } else {
                    None
                }
            }
            fn from_i64(x: i64) -> Option<Self> {
                <$t>::try_from(x).ok()
            }
            fn from_u64(x: u64) -> Option<Self> {
                <$t>::try_from(x).ok()
            }
        }
    };
}
int_elem!(i8, as_i8, I8);
int_elem!(u8, as_u8, U8);
int_elem!(i16, as_i16, I16);
int_elem!(u16, as_u16, U16);
int_elem!(i32, as_i32, I32);
int_elem!(u32, as_u32, U32);
int_elem!(i64, as_i64, I64);
int_elem!(u64, as_u64, U64);

impl Elem for f64 {
    fn get(n: &Nums) -> Option<&[Self]> {
        n.as_f64()
    }
    fn wrap(v: Vec<Self>) -> Nums {
        Nums::F64(v)
    }
    fn from_f64(x: f64) -> Option<Self> {
        Some(x)
    }
    fn from_i64(x: i64) -> Option<Self> {
        Some(x as f64)
    }
    fn from_u64(x: u64) -> Option<Self> {
        Some(x as f64)
    }
}

impl Elem for f32 {
    fn get(n: &Nums) -> Option<&[Self]> {
        n.as_f32()
    }
    fn wrap(v: Vec<Self>) -> Nums {
        Nums::F32(v)
    }
    fn from_f64(x: f64) -> Option<Self> {
        Some(x as f32)
    }
    fn from_i64(x: i64) -> Option<Self> {
        Some(x as f32)
    }
    fn from_u64(x: u64) -> Option<Self> {
        Some(x as f32)
    }
}

fn convert<T: Elem>(n: &Nums) -> Option<Vec<T>> {
    fn each<S: Copy, T>(v: &[S], f: impl Fn(S) -> Option<T>) -> Option<Vec<T>> {
        v.iter().map(|x| f(*x)).collect()
    }
    match n {
        Nums::I8(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::U8(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::I16(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::U16(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::I32(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::U32(v) => each(v, |x| T::from_i64(x as i64)),
        Nums::I64(v) => each(v, T::from_i64),
        Nums::U64(v) => each(v, T::from_u64),
        Nums::F32(v) => each(v, |x| T::from_f64(x as f64)),
        Nums::F64(v) => each(v, T::from_f64),
    }
}

fn convert_items<T: Elem>(items: &[Box<tca_value>]) -> Option<Vec<T>> {
    items
        .iter()
        .map(|x| match &x.node {
            Node::Int(i) => T::from_i64(*i),
            Node::UInt(u) => T::from_u64(*u),
            Node::Double(d) => T::from_f64(*d),
            _ => None,
        })
        .collect()
}

/// The elements of `v` as contiguous `T`s: directly when stored so, else converted once
/// (exactly: an integer type only takes integral values in range) and kept in the value.
pub(crate) fn numbers<T: Elem>(v: &tca_value) -> Option<(*const T, usize)> {
    let ptr = |s: &[T]| (if s.is_empty() { std::ptr::NonNull::<T>::dangling().as_ptr() as *const T } else { s.as_ptr() }, s.len());
    let made = match &v.node {
        Node::Nums(n) => {
            if let Some(s) = T::get(n) {
                return Some(ptr(s));
            }
            convert::<T>(n)?
        }
        Node::Array(items) => convert_items::<T>(items)?,
        _ => return None,
    };
    let mut cache = v.cache.lock().ok()?;
    if let Some(s) = cache.iter().find_map(|n| T::get(n)) {
        return Some(ptr(s));
    }
    cache.push(T::wrap(made));
    let s = T::get(cache.last()?)?;
    // The Vec inside the cached Nums never moves while the value lives (the cache only grows).
    Some(ptr(s))
}

pub(crate) fn new_numbers<T: Elem>(data: *const T, len: usize) -> Option<Box<tca_value>> {
    if data.is_null() && len > 0 {
        return None;
    }
    let v = if len == 0 { Vec::new() } else { unsafe { std::slice::from_raw_parts(data, len) }.to_vec() };
    Some(tca_value::new(Node::Nums(T::wrap(v))))
}

// ------------------------------------------------------------------------- readers

pub(crate) fn type_of(v: &tca_value) -> tca_type {
    v.kind()
}

pub(crate) fn len(v: &tca_value) -> usize {
    match &v.node {
        Node::Str(s) => s.len() - 1,
        Node::Array(a) => a.len(),
        Node::Nums(n) => n.len(),
        Node::Struct(f) => f.len(),
        _ => 0,
    }
}

pub(crate) fn at(v: &tca_value, i: usize) -> Option<&tca_value> {
    match &v.node {
        Node::Array(a) => a.get(i).map(|b| &**b),
        Node::Struct(f) => f.get(i).map(|(_, b)| &**b),
        Node::Nums(n) => {
            let elems = v.elems.get_or_init(|| match nums_json(n) {
                Ok(Value::Array(items)) => items.iter().map(tca_value::from_json).collect(),
                _ => match n {
                    // non-finite floats: keep them as doubles
                    Nums::F64(x) => x.iter().map(|d| tca_value::new(Node::Double(*d))).collect(),
                    Nums::F32(x) => x.iter().map(|d| tca_value::new(Node::Double(*d as f64))).collect(),
                    _ => Vec::new(),
                },
            });
            elems.get(i).map(|b| &**b)
        }
        _ => None,
    }
}

pub(crate) fn field<'a>(v: &'a tca_value, name: &[u8]) -> Option<&'a tca_value> {
    match &v.node {
        Node::Struct(f) => f.iter().find(|(k, _)| &k[..k.len() - 1] == name).map(|(_, b)| &**b),
        _ => None,
    }
}

pub(crate) fn field_name(v: &tca_value, i: usize) -> *const c_char {
    match &v.node {
        Node::Struct(f) => f.get(i).map(|(k, _)| k.as_ptr() as *const c_char).unwrap_or(std::ptr::null()),
        _ => std::ptr::null(),
    }
}

pub(crate) fn as_string(v: &tca_value) -> Option<(*const c_char, usize)> {
    match &v.node {
        Node::Str(s) => Some((s.as_ptr() as *const c_char, s.len() - 1)),
        _ => None,
    }
}

pub(crate) fn as_int(v: &tca_value) -> Option<i64> {
    match &v.node {
        Node::Int(i) => Some(*i),
        Node::UInt(u) => i64::try_from(*u).ok(),
        Node::Double(d) if d.fract() == 0.0 && d.abs() < 9.2e18 => Some(*d as i64),
        _ => None,
    }
}

pub(crate) fn as_uint(v: &tca_value) -> Option<u64> {
    match &v.node {
        Node::Int(i) => u64::try_from(*i).ok(),
        Node::UInt(u) => Some(*u),
        Node::Double(d) if d.fract() == 0.0 && *d >= 0.0 && *d < 1.8e19 => Some(*d as u64),
        _ => None,
    }
}

pub(crate) fn as_double(v: &tca_value) -> Option<f64> {
    match &v.node {
        Node::Int(i) => Some(*i as f64),
        Node::UInt(u) => Some(*u as f64),
        Node::Double(d) => Some(*d),
        _ => None,
    }
}

pub(crate) fn as_bool(v: &tca_value) -> Option<bool> {
    match &v.node {
        Node::Bool(b) => Some(*b),
        _ => None,
    }
}

// ------------------------------------------------------------------------ builders

pub(crate) fn new_string(bytes: &[u8]) -> Result<Box<tca_value>, Fail> {
    let s = std::str::from_utf8(bytes).map_err(|e| Fail::invalid(format!("a string must be UTF-8: {e}")))?;
    Ok(tca_value::new(Node::Str(nul_terminated(s))))
}

pub(crate) fn push(arr: &mut tca_value, item: Box<tca_value>) -> Result<(), Fail> {
    arr.touched();
    match &mut arr.node {
        Node::Array(a) => {
            a.push(item);
            Ok(())
        }
        Node::Nums(n) => {
            // an array of numbers becomes a general array
            let items: Vec<Box<tca_value>> = match nums_json(n) {
                Ok(Value::Array(xs)) => xs.iter().map(tca_value::from_json).collect(),
                _ => return Err(Fail::invalid("cannot push onto an array of non-finite numbers")),
            };
            let mut items = items;
            items.push(item);
            arr.node = Node::Array(items);
            Ok(())
        }
        _ => Err(Fail::invalid("tca_value_array_push: the value is not an array")),
    }
}

pub(crate) fn set_field(st: &mut tca_value, name: &str, item: Box<tca_value>) -> Result<(), Fail> {
    st.touched();
    match &mut st.node {
        Node::Struct(f) => {
            let key = nul_terminated(name);
            match f.iter_mut().find(|(k, _)| *k == key) {
                Some(slot) => slot.1 = item,
                None => f.push((key, item)),
            }
            Ok(())
        }
        _ => Err(Fail::invalid("tca_value_struct_set: the value is not a struct")),
    }
}
