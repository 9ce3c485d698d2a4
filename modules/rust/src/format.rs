//! The tca format language and its byte stream (`modules/vectors/README.md`).
//!
//! ```
//! use tca::format::Registry;
//! use serde_json::json;
//!
//! let mut reg = Registry::new();
//! reg.define("Point", "{x: double, y: double}").unwrap();
//! let path = reg.compile("{int, <Point:1>}").unwrap();
//! let bytes = path.encode(&json!([1, [{"x": 0.0, "y": 1.0}]])).unwrap();
//! assert_eq!(path.decode(&bytes).unwrap(), json!([1, [{"x": 0.0, "y": 1.0}]]));
//! ```
//!
//! Values are `serde_json::Value`s, mapped as in the README's §3: integers are JSON
//! integers, `float`/`double` JSON floats (encode also takes integers), `boolean`
//! booleans, `char` a one-character string (code point < 256), `string` a string,
//! positional structs and arrays JSON arrays, named structs JSON objects with exactly
//! the field names, a pointer `null` or the target's value, an enum its label (encode
//! also takes the index), the empty format `null`.
//!
//! One limit of the JSON value type: a `float`/`double` NaN or infinity on the wire
//! cannot become a `serde_json::Value`, so decoding one is a [`DataError`].

use std::collections::{HashMap, HashSet};
use std::fmt;
use std::sync::Arc;

use serde_json::{Map, Number, Value};

/// Largest fixed-array dimension, and largest element count of one fixed array.
pub const MAX_DIMENSION: u64 = (1 << 31) - 1;

/// Deepest nesting of values the codec follows (recursive formats such as lists).
pub const MAX_DEPTH: usize = 1000;

/// Most empty lists a multi-dimensional variable array with no elements may decode to
/// (lengths `(2^64-1, 0)` are refused instead of building 2^64 empty lists).
pub const MAX_EMPTY_LISTS: usize = 1 << 20;

// ------------------------------------------------------------------------- errors

/// A format text is malformed or refers to something undefined or circular.
///
/// `position` is the 0-based offset, in Unicode code points, into `text` (the text
/// at fault: the compiled format, or the named format that contains the problem).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FormatError {
    pub message: String,
    pub text: String,
    pub position: Option<usize>,
}

impl FormatError {
    fn plain(message: impl Into<String>) -> Self {
        FormatError { message: message.into(), text: String::new(), position: None }
    }
}

impl fmt::Display for FormatError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.position {
            Some(p) => write!(f, "{} at position {} in format {:?}", self.message, p, self.text),
            None => f.write_str(&self.message),
        }
    }
}

impl std::error::Error for FormatError {}

/// A value does not fit a format, or bytes do not decode under it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataError(pub String);

impl fmt::Display for DataError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for DataError {}

// ------------------------------------------------------------------------- tree

/// The primitive types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Prim {
    Char,
    Byte,
    UByte,
    Short,
    UShort,
    Int,
    UInt,
    Long,
    ULong,
    Float,
    Double,
    Boolean,
    String,
}

impl Prim {
    pub fn from_name(s: &str) -> Option<Prim> {
        Some(match s {
            "char" => Prim::Char,
            "byte" => Prim::Byte,
            "ubyte" => Prim::UByte,
            "short" => Prim::Short,
            "ushort" => Prim::UShort,
            "int" => Prim::Int,
            "uint" => Prim::UInt,
            "long" => Prim::Long,
            "ulong" => Prim::ULong,
            "float" => Prim::Float,
            "double" => Prim::Double,
            "boolean" => Prim::Boolean,
            "string" => Prim::String,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Prim::Char => "char",
            Prim::Byte => "byte",
            Prim::UByte => "ubyte",
            Prim::Short => "short",
            Prim::UShort => "ushort",
            Prim::Int => "int",
            Prim::UInt => "uint",
            Prim::Long => "long",
            Prim::ULong => "ulong",
            Prim::Float => "float",
            Prim::Double => "double",
            Prim::Boolean => "boolean",
            Prim::String => "string",
        }
    }

    pub fn is_integer(self) -> bool {
        matches!(
            self,
            Prim::Byte | Prim::UByte | Prim::Short | Prim::UShort | Prim::Int | Prim::UInt | Prim::Long | Prim::ULong
        )
    }

    /// Bytes on the wire (strings: the minimum, their length prefix).
    fn size(self) -> usize {
        match self {
            Prim::Char | Prim::Byte | Prim::UByte | Prim::Boolean => 1,
            Prim::Short | Prim::UShort => 2,
            Prim::Int | Prim::UInt | Prim::Float | Prim::String => 4,
            Prim::Long | Prim::ULong | Prim::Double => 8,
        }
    }

    /// Inclusive range of an integer primitive.
    fn range(self) -> (i128, i128) {
        match self {
            Prim::Byte => (i8::MIN as i128, i8::MAX as i128),
            Prim::UByte => (0, u8::MAX as i128),
            Prim::Short => (i16::MIN as i128, i16::MAX as i128),
            Prim::UShort => (0, u16::MAX as i128),
            Prim::Int => (i32::MIN as i128, i32::MAX as i128),
            Prim::UInt => (0, u32::MAX as i128),
            Prim::Long => (i64::MIN as i128, i64::MAX as i128),
            Prim::ULong => (0, u64::MAX as i128),
            _ => (0, -1),
        }
    }
}

fn is_primitive_name(s: &str) -> bool {
    Prim::from_name(s).is_some()
}

/// True when `name` is an identifier of the format language.
pub fn is_identifier(name: &str) -> bool {
    let mut cs = name.chars();
    match cs.next() {
        Some(c) if c.is_ascii_alphabetic() || c == '_' => {}
        _ => return false,
    }
    cs.all(|c| c.is_ascii_alphanumeric() || c == '_')
}

#[derive(Debug, Clone)]
enum DimRef {
    Num(u64),
    Name(String),
}

#[derive(Debug, Clone)]
struct Dim {
    dref: DimRef,
    index: usize,
    pos: usize,
}

#[derive(Debug, Clone)]
struct Field {
    name: Option<String>,
    ty: Node,
    #[allow(dead_code)]
    pos: usize,
}

#[derive(Debug, Clone)]
enum Node {
    Prim(Prim, usize),
    Ref(String, usize),
    Struct { fields: Vec<Field>, named: bool },
    Enum { labels: Vec<String> },
    Fixed { elem: Box<Node>, dims: Vec<u64> },
    Var { elem: Box<Node>, dims: Vec<Dim> },
    Pointer { target: Box<Node> },
}

impl Node {
    fn pos(&self) -> usize {
        match self {
            Node::Prim(_, p) | Node::Ref(_, p) => *p,
            _ => 0,
        }
    }
}

/// The canonical text of a tree (`None`: the empty format).
fn canonical(node: Option<&Node>) -> String {
    let mut out = String::new();
    if let Some(n) = node {
        write_canonical(n, &mut out);
    }
    out
}

fn write_canonical(node: &Node, out: &mut String) {
    match node {
        Node::Prim(p, _) => out.push_str(p.name()),
        Node::Ref(n, _) => out.push_str(n),
        Node::Struct { fields, .. } => {
            out.push('{');
            for (i, f) in fields.iter().enumerate() {
                if i > 0 {
                    out.push_str(", ");
                }
                if let Some(n) = &f.name {
                    out.push_str(n);
                    out.push_str(": ");
                }
                write_canonical(&f.ty, out);
            }
            out.push('}');
        }
        Node::Enum { labels } => {
            out.push_str("{enum ");
            out.push_str(&labels.join(", "));
            out.push('}');
        }
        Node::Fixed { elem, dims } => {
            out.push('[');
            write_canonical(elem, out);
            out.push(':');
            out.push_str(&dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(","));
            out.push(']');
        }
        Node::Var { elem, dims } => {
            out.push('<');
            write_canonical(elem, out);
            out.push(':');
            let ds: Vec<String> = dims
                .iter()
                .map(|d| match &d.dref {
                    DimRef::Num(n) => n.to_string(),
                    DimRef::Name(s) => s.clone(),
                })
                .collect();
            out.push_str(&ds.join(","));
            out.push('>');
        }
        Node::Pointer { target } => {
            out.push('*');
            write_canonical(target, out);
        }
    }
}

// ------------------------------------------------------------------------- tokens

#[derive(Debug, Clone, PartialEq, Eq)]
enum Tok {
    Punct(char),
    Ident(String),
    Int(String),
    Bad(char),
    End,
}

#[derive(Debug, Clone)]
struct Token {
    tok: Tok,
    pos: usize,
}

fn tokenize(chars: &[char]) -> Vec<Token> {
    let mut toks = Vec::new();
    let n = chars.len();
    let mut i = 0;
    while i < n {
        let c = chars[i];
        if matches!(c, ' ' | '\t' | '\r' | '\n') {
            i += 1;
        } else if "{}[]<>*:,".contains(c) {
            toks.push(Token { tok: Tok::Punct(c), pos: i });
            i += 1;
        } else if c.is_ascii_alphabetic() || c == '_' {
            let mut j = i + 1;
            while j < n && (chars[j].is_ascii_alphanumeric() || chars[j] == '_') {
                j += 1;
            }
            toks.push(Token { tok: Tok::Ident(chars[i..j].iter().collect()), pos: i });
            i = j;
        } else if c.is_ascii_digit() {
            let mut j = i + 1;
            while j < n && chars[j].is_ascii_digit() {
                j += 1;
            }
            toks.push(Token { tok: Tok::Int(chars[i..j].iter().collect()), pos: i });
            i = j;
        } else {
            // Reported only when the parser gets there: errors come left to right.
            toks.push(Token { tok: Tok::Bad(c), pos: i });
            break;
        }
    }
    toks.push(Token { tok: Tok::End, pos: n });
    toks
}

fn describe(t: &Tok) -> String {
    match t {
        Tok::End => "the end of the format".into(),
        Tok::Punct(c) | Tok::Bad(c) => format!("{:?}", c.to_string()),
        Tok::Ident(s) | Tok::Int(s) => format!("{:?}", s),
    }
}

fn parse_u64_saturating(s: &str) -> u64 {
    s.bytes().fold(0u64, |acc, b| acc.saturating_mul(10).saturating_add((b - b'0') as u64))
}

// ------------------------------------------------------------------------- parser

struct Parser<'a> {
    text: &'a str,
    toks: Vec<Token>,
    i: usize,
}

type PResult<T> = Result<T, FormatError>;

impl<'a> Parser<'a> {
    fn error(&self, message: impl Into<String>, pos: usize) -> FormatError {
        FormatError { message: message.into(), text: self.text.to_string(), position: Some(pos) }
    }

    fn peek(&self, ahead: usize) -> PResult<&Token> {
        let t = &self.toks[(self.i + ahead).min(self.toks.len() - 1)];
        if let Tok::Bad(c) = t.tok {
            return Err(self.error(format!("unexpected character {:?}", c.to_string()), t.pos));
        }
        Ok(t)
    }

    fn next(&mut self) -> PResult<Token> {
        let t = self.peek(0)?.clone();
        self.i += 1;
        Ok(t)
    }

    fn is_punct(&self, c: char, ahead: usize) -> PResult<bool> {
        Ok(self.peek(ahead)?.tok == Tok::Punct(c))
    }

    fn expect_punct(&mut self, c: char, what: &str) -> PResult<Token> {
        let t = self.peek(0)?;
        if t.tok != Tok::Punct(c) {
            return Err(self.error(format!("expected {}, found {}", what, describe(&t.tok)), t.pos));
        }
        self.next()
    }

    fn parse(&mut self) -> PResult<Node> {
        let node = self.ty(None)?;
        let t = self.peek(0)?;
        if t.tok != Tok::End {
            return Err(self.error(format!("unexpected {} after the end of the format", describe(&t.tok)), t.pos));
        }
        Ok(node)
    }

    /// One type; `fields` are the earlier fields of the enclosing struct when this
    /// type is directly a struct field (the only place a variable array may be).
    fn ty(&mut self, fields: Option<&[Field]>) -> PResult<Node> {
        let t = self.peek(0)?.clone();
        match &t.tok {
            Tok::Ident(name) => {
                self.next()?;
                if let Some(p) = Prim::from_name(name) {
                    return Ok(Node::Prim(p, t.pos));
                }
                if name == "enum" {
                    return Err(self.error("'enum' must come right after '{'", t.pos));
                }
                Ok(Node::Ref(name.clone(), t.pos))
            }
            Tok::Punct('{') => self.structure(),
            Tok::Punct('[') => self.fixed_array(),
            Tok::Punct('*') => {
                self.next()?;
                if self.is_punct('*', 0)? {
                    let p = self.peek(0)?.pos;
                    return Err(self.error("a pointer to a pointer is not allowed (None would be ambiguous)", p));
                }
                let target = self.ty(None)?;
                Ok(Node::Pointer { target: Box::new(target) })
            }
            Tok::Punct('<') => match fields {
                None => Err(self.error("a variable array must be directly a field of a struct", t.pos)),
                Some(f) => self.var_array(f),
            },
            other => Err(self.error(format!("expected a type, found {}", describe(other)), t.pos)),
        }
    }

    fn structure(&mut self) -> PResult<Node> {
        self.next()?; // "{"
        let first = self.peek(0)?.clone();
        if first.tok == Tok::Ident("enum".into()) && !self.is_punct(':', 1)? {
            return self.enumeration();
        }
        if self.is_punct('}', 0)? {
            let p = self.peek(0)?.pos;
            return Err(self.error("a struct needs at least one field", p));
        }
        let mut fields: Vec<Field> = Vec::new();
        let mut named: Option<bool> = None;
        loop {
            let start = self.peek(0)?.clone();
            let is_named = matches!(start.tok, Tok::Ident(_)) && self.is_punct(':', 1)?;
            match named {
                None => named = Some(is_named),
                Some(n) if n != is_named => {
                    return Err(self.error("a struct cannot mix named and positional fields", start.pos));
                }
                _ => {}
            }
            let mut name = None;
            if is_named {
                if let Tok::Ident(n) = &start.tok {
                    if fields.iter().any(|f| f.name.as_deref() == Some(n.as_str())) {
                        return Err(self.error(format!("duplicate field name {:?}", n), start.pos));
                    }
                    name = Some(n.clone());
                }
                self.next()?;
                self.next()?; // ":"
            }
            let ty = self.ty(Some(&fields))?;
            fields.push(Field { name, ty, pos: start.pos });
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('}', "',' or '}'")?;
            return Ok(Node::Struct { fields, named: named.unwrap_or(false) });
        }
    }

    fn enumeration(&mut self) -> PResult<Node> {
        self.next()?; // "enum"
        let mut labels: Vec<String> = Vec::new();
        loop {
            let t = self.peek(0)?.clone();
            let label = match &t.tok {
                Tok::Ident(s) => s.clone(),
                other => return Err(self.error(format!("expected an enum label, found {}", describe(other)), t.pos)),
            };
            if labels.contains(&label) {
                return Err(self.error(format!("duplicate enum label {:?}", label), t.pos));
            }
            labels.push(label);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('}', "',' or '}'")?;
            return Ok(Node::Enum { labels });
        }
    }

    fn fixed_array(&mut self) -> PResult<Node> {
        self.next()?; // "["
        let elem = self.ty(None)?;
        self.expect_punct(':', "':' and the array dimensions")?;
        let mut dims = Vec::new();
        let mut total: u64 = 1;
        loop {
            let t = self.peek(0)?.clone();
            let value = match &t.tok {
                Tok::Int(s) => parse_u64_saturating(s),
                other => {
                    return Err(self.error(format!("expected an array dimension, found {}", describe(other)), t.pos))
                }
            };
            if value < 1 {
                return Err(self.error("an array dimension must be at least 1", t.pos));
            }
            total = total.saturating_mul(value);
            if total > MAX_DIMENSION {
                return Err(self.error(format!("the array has more than {} elements", MAX_DIMENSION), t.pos));
            }
            dims.push(value);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct(']', "',' or ']'")?;
            return Ok(Node::Fixed { elem: Box::new(elem), dims });
        }
    }

    fn var_array(&mut self, fields: &[Field]) -> PResult<Node> {
        self.next()?; // "<"
        let elem = self.ty(None)?;
        self.expect_punct(':', "':' and the length field(s)")?;
        let mut dims = Vec::new();
        loop {
            let t = self.peek(0)?.clone();
            dims.push(self.dim(&t, fields)?);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('>', "',' or '>'")?;
            return Ok(Node::Var { elem: Box::new(elem), dims });
        }
    }

    fn dim(&self, t: &Token, fields: &[Field]) -> PResult<Dim> {
        let (dref, index) = match &t.tok {
            Tok::Int(s) => {
                let r = parse_u64_saturating(s);
                if r < 1 || r > fields.len() as u64 {
                    let msg = if fields.is_empty() {
                        format!("length field {} must come before the array, and no field does", s)
                    } else {
                        format!("length field {} must be one of the fields before the array (1..{})", s, fields.len())
                    };
                    return Err(self.error(msg, t.pos));
                }
                (DimRef::Num(r), (r - 1) as usize)
            }
            Tok::Ident(name) => {
                if !fields.is_empty() && fields[0].name.is_none() {
                    return Err(self.error(
                        format!("length field {:?} given by name, but the struct's fields have no names", name),
                        t.pos,
                    ));
                }
                match fields.iter().position(|f| f.name.as_deref() == Some(name.as_str())) {
                    Some(i) => (DimRef::Name(name.clone()), i),
                    None => {
                        return Err(self.error(format!("no field named {:?} comes before the array", name), t.pos))
                    }
                }
            }
            other => {
                return Err(self.error(
                    format!("expected a length field (number or name), found {}", describe(other)),
                    t.pos,
                ))
            }
        };
        match &fields[index].ty {
            Node::Prim(p, _) => {
                if !p.is_integer() {
                    return Err(self.error(format!("length field is {}, not an integer type", p.name()), t.pos));
                }
            }
            Node::Ref(..) => {} // checked once the name is resolved
            other => {
                return Err(self.error(
                    format!("length field is {}, not an integer type", canonical(Some(other))),
                    t.pos,
                ))
            }
        }
        Ok(Dim { dref, index, pos: t.pos })
    }
}

fn parse(text: &str) -> PResult<Option<Node>> {
    if text.chars().all(|c| matches!(c, ' ' | '\t' | '\r' | '\n')) {
        return Ok(None);
    }
    let chars: Vec<char> = text.chars().collect();
    let mut p = Parser { text, toks: tokenize(&chars), i: 0 };
    p.parse().map(Some)
}

/// The canonical text of a format (`Format::text` of its compiled form), without a
/// registry: names are not resolved. Error if the text does not parse.
pub fn canonical_text(text: &str) -> Result<String, FormatError> {
    Ok(canonical(parse(text)?.as_ref()))
}

// ------------------------------------------------------------------------- registry

#[derive(Debug, Clone)]
struct Definition {
    text: String,
    canonical: String,
    tree: Node,
}

/// Named formats, and the cache of formats compiled against them.
///
/// Names are defined once (redefining with the same canonical text is a no-op, with
/// another text an error). A definition may refer to names not defined yet; they must
/// exist by the time a format using them is compiled.
#[derive(Debug, Default, Clone)]
pub struct Registry {
    defs: HashMap<String, Definition>,
    order: Vec<String>,
    valid: HashSet<String>,
    cache: HashMap<String, Arc<Format>>,
}

impl Registry {
    pub fn new() -> Self {
        Self::default()
    }

    /// Define format `name` as `text`.
    pub fn define(&mut self, name: &str, text: &str) -> Result<(), FormatError> {
        if !is_identifier(name) || is_primitive_name(name) || name == "enum" {
            return Err(FormatError::plain(format!(
                "invalid format name {:?}: it must be an identifier ([A-Za-z_][A-Za-z0-9_]*) and not a primitive or 'enum'",
                name
            )));
        }
        let tree = match parse(text)? {
            Some(t) => t,
            None => return Err(FormatError::plain(format!("format {:?} needs a non-empty definition", name))),
        };
        let canon = canonical(Some(&tree));
        if let Some(old) = self.defs.get(name) {
            if old.canonical == canon {
                return Ok(());
            }
            return Err(FormatError::plain(format!(
                "format {:?} is already defined as {:?}; cannot redefine it as {:?}",
                name, old.canonical, canon
            )));
        }
        self.defs.insert(name.to_string(), Definition { text: text.to_string(), canonical: canon, tree });
        let mut ck = Checker::new(self, true);
        if let Err(e) = ck.check_name(name) {
            self.defs.remove(name);
            return Err(e);
        }
        self.order.push(name.to_string());
        Ok(())
    }

    /// The defined names, in definition order.
    pub fn names(&self) -> Vec<String> {
        self.order.clone()
    }

    pub fn contains(&self, name: &str) -> bool {
        self.defs.contains_key(name)
    }

    /// The canonical text of named format `name`.
    pub fn text(&self, name: &str) -> Option<&str> {
        self.defs.get(name).map(|d| d.canonical.as_str())
    }

    /// Compile `text` against the registry (cached by text).
    pub fn compile(&mut self, text: &str) -> Result<Arc<Format>, FormatError> {
        if let Some(f) = self.cache.get(text) {
            return Ok(f.clone());
        }
        let tree = parse(text)?;
        let canon = canonical(tree.as_ref());
        if let Some(f) = self.cache.get(&canon).cloned() {
            self.cache.insert(text.to_string(), f.clone());
            return Ok(f);
        }
        let f = match tree {
            None => Arc::new(Format { text: canon.clone(), arena: Vec::new(), root: None, min: Vec::new() }),
            Some(tree) => {
                let mut ck = Checker::new(self, false);
                ck.check_tree(&tree, text)?;
                let done: Vec<String> = ck.color.keys().cloned().collect();
                self.valid.extend(done);
                let mut b = Builder { reg: self, arena: Vec::new(), named: HashMap::new() };
                let root = b.build(&tree);
                let arena = b.arena;
                let min = min_sizes(&arena);
                Arc::new(Format { text: canon.clone(), arena, root: Some(root), min })
            }
        };
        self.cache.insert(canon, f.clone());
        self.cache.insert(text.to_string(), f.clone());
        Ok(f)
    }
}

/// The registry-dependent checks: names defined, no recursion except through a
/// pointer, no pointer to a (named) pointer, variable-array length fields of a named
/// integer type. Depth-first over references not under a pointer (gray = on the path);
/// references under a pointer start new searches later.
struct Checker<'r> {
    reg: &'r Registry,
    allow_undefined: bool,
    color: HashMap<String, bool>, // false: gray (on the path), true: black (done)
    path: Vec<String>,
    later: Vec<String>,
}

impl<'r> Checker<'r> {
    fn new(reg: &'r Registry, allow_undefined: bool) -> Self {
        Checker { reg, allow_undefined, color: HashMap::new(), path: Vec::new(), later: Vec::new() }
    }

    fn check_name(&mut self, name: &str) -> PResult<()> {
        self.root(name)?;
        self.drain()
    }

    fn check_tree(&mut self, tree: &Node, text: &str) -> PResult<()> {
        self.walk(tree, text, None, false)?;
        self.drain()
    }

    fn drain(&mut self) -> PResult<()> {
        while let Some(name) = self.later.pop() {
            if !self.color.contains_key(&name) && !self.reg.valid.contains(&name) {
                self.root(&name)?;
            }
        }
        Ok(())
    }

    fn root(&mut self, name: &str) -> PResult<()> {
        let reg = self.reg;
        let d = &reg.defs[name];
        self.color.insert(name.to_string(), false);
        self.path.push(name.to_string());
        self.walk(&d.tree, &d.text, Some(name), false)?;
        self.path.pop();
        self.color.insert(name.to_string(), true);
        Ok(())
    }

    fn error(&self, message: String, text: &str, owner: Option<&str>, pos: usize) -> FormatError {
        let message = match owner {
            Some(o) => format!("in format {:?}: {}", o, message),
            None => message,
        };
        FormatError { message, text: text.to_string(), position: Some(pos) }
    }

    /// `node` with named references followed; None if undefined or circular.
    fn finalize<'n>(&self, mut node: &'n Node) -> Option<&'n Node>
    where
        'r: 'n,
    {
        let mut seen = HashSet::new();
        while let Node::Ref(name, _) = node {
            let d = self.reg.defs.get(name)?;
            if !seen.insert(name.clone()) {
                return None;
            }
            node = &d.tree;
        }
        Some(node)
    }

    fn walk(&mut self, node: &Node, text: &str, owner: Option<&str>, under_pointer: bool) -> PResult<()> {
        match node {
            Node::Ref(name, pos) => {
                if !self.reg.defs.contains_key(name) {
                    if self.allow_undefined {
                        return Ok(());
                    }
                    return Err(self.error(format!("undefined format name {:?}", name), text, owner, *pos));
                }
                if under_pointer {
                    self.later.push(name.clone());
                    return Ok(());
                }
                match self.color.get(name) {
                    Some(false) => {
                        let at = self.path.iter().position(|n| n == name).unwrap_or(0);
                        let mut cycle: Vec<String> = self.path[at..].to_vec();
                        cycle.push(name.clone());
                        return Err(self.error(
                            format!(
                                "format {:?} contains itself without a pointer in between ({})",
                                name,
                                cycle.join(" -> ")
                            ),
                            text,
                            owner,
                            *pos,
                        ));
                    }
                    None if !self.reg.valid.contains(name) => self.root(name)?,
                    _ => {}
                }
            }
            Node::Struct { fields, .. } => {
                for f in fields {
                    if let Node::Var { dims, .. } = &f.ty {
                        for d in dims {
                            let fty = &fields[d.index].ty;
                            if let Node::Ref(rname, _) = fty {
                                if let Some(fin) = self.finalize(fty) {
                                    let ok = matches!(fin, Node::Prim(p, _) if p.is_integer());
                                    if !ok {
                                        let shown = match &d.dref {
                                            DimRef::Num(n) => n.to_string(),
                                            DimRef::Name(s) => format!("{:?}", s),
                                        };
                                        return Err(self.error(
                                            format!(
                                                "length field {} is {} = {}, not an integer type",
                                                shown,
                                                rname,
                                                canonical(Some(fin))
                                            ),
                                            text,
                                            owner,
                                            d.pos,
                                        ));
                                    }
                                }
                            }
                        }
                    }
                    self.walk(&f.ty, text, owner, under_pointer)?;
                }
            }
            Node::Fixed { elem, .. } | Node::Var { elem, .. } => self.walk(elem, text, owner, under_pointer)?,
            Node::Pointer { target } => {
                if let Some(Node::Pointer { .. }) = self.finalize(target) {
                    return Err(self.error(
                        format!(
                            "{} is a pointer; a pointer to a pointer is not allowed (None would be ambiguous)",
                            canonical(Some(target))
                        ),
                        text,
                        owner,
                        target.pos(),
                    ));
                }
                self.walk(target, text, owner, true)?;
            }
            Node::Prim(..) | Node::Enum { .. } => {}
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------- compiled codec

#[derive(Debug, Clone)]
struct CField {
    name: Option<String>,
    /// The field's type; for a variable array, its element type.
    ty: usize,
    /// For a variable array: the 0-based indices of its length fields.
    var_dims: Option<Vec<usize>>,
}

#[derive(Debug, Clone)]
enum C {
    Placeholder,
    Prim(Prim),
    Struct { fields: Vec<CField>, named: bool },
    Enum(Vec<String>),
    Fixed { elem: usize, dims: Vec<usize> },
    Pointer(usize),
}

struct Builder<'r> {
    reg: &'r Registry,
    arena: Vec<C>,
    named: HashMap<String, usize>,
}

impl<'r> Builder<'r> {
    fn push(&mut self, c: C) -> usize {
        self.arena.push(c);
        self.arena.len() - 1
    }

    fn build(&mut self, node: &Node) -> usize {
        match node {
            Node::Prim(p, _) => self.push(C::Prim(*p)),
            Node::Ref(name, _) => self.named(name),
            Node::Struct { fields, named } => {
                let mut cf = Vec::with_capacity(fields.len());
                for f in fields {
                    match &f.ty {
                        Node::Var { elem, dims } => {
                            let e = self.build(elem);
                            cf.push(CField {
                                name: f.name.clone(),
                                ty: e,
                                var_dims: Some(dims.iter().map(|d| d.index).collect()),
                            });
                        }
                        other => {
                            let t = self.build(other);
                            cf.push(CField { name: f.name.clone(), ty: t, var_dims: None });
                        }
                    }
                }
                self.push(C::Struct { fields: cf, named: *named })
            }
            Node::Enum { labels } => self.push(C::Enum(labels.clone())),
            Node::Fixed { elem, dims } => {
                let e = self.build(elem);
                self.push(C::Fixed { elem: e, dims: dims.iter().map(|d| *d as usize).collect() })
            }
            Node::Pointer { target } => {
                let t = self.build(target);
                self.push(C::Pointer(t))
            }
            Node::Var { .. } => unreachable!("the parser allows variable arrays only as struct fields"),
        }
    }

    fn named(&mut self, name: &str) -> usize {
        if let Some(&i) = self.named.get(name) {
            return i; // done, or being built (recursion through a pointer: the checker made sure)
        }
        let slot = self.push(C::Placeholder);
        self.named.insert(name.to_string(), slot);
        let tree = self.reg.defs[name].tree.clone();
        let built = self.build(&tree);
        self.arena[slot] = self.arena[built].clone();
        slot
    }
}

/// Minimum encoded size of every arena node (pointers: 1, so recursion ends).
fn min_sizes(arena: &[C]) -> Vec<usize> {
    fn go(arena: &[C], i: usize, memo: &mut Vec<Option<usize>>) -> usize {
        if let Some(v) = memo[i] {
            return v;
        }
        let v = match &arena[i] {
            C::Placeholder => 0,
            C::Prim(p) => p.size(),
            C::Enum(_) => 4,
            C::Pointer(_) => 1,
            C::Fixed { elem, dims } => {
                let n: usize = dims.iter().product();
                n.saturating_mul(go(arena, *elem, memo))
            }
            C::Struct { fields, .. } => {
                let mut s = 0usize;
                for f in fields {
                    if f.var_dims.is_none() {
                        s = s.saturating_add(go(arena, f.ty, memo));
                    } else {
                        go(arena, f.ty, memo);
                    }
                }
                s
            }
        };
        memo[i] = Some(v);
        v
    }
    let mut memo = vec![None; arena.len()];
    (0..arena.len()).map(|i| go(arena, i, &mut memo)).collect()
}

/// A compiled format: `encode` values to bytes and `decode` bytes to values.
#[derive(Debug)]
pub struct Format {
    text: String,
    arena: Vec<C>,
    root: Option<usize>,
    min: Vec<usize>,
}

/// An error inside the codec, with the path to the offending item.
struct Fail {
    message: String,
    path: Vec<String>,
}

type CResult<T> = Result<T, Fail>;

fn fail<T>(message: impl Into<String>) -> CResult<T> {
    Err(Fail { message: message.into(), path: Vec::new() })
}

fn at<T>(r: CResult<T>, seg: impl FnOnce() -> String) -> CResult<T> {
    r.map_err(|mut f| {
        f.path.push(seg());
        f
    })
}

fn show(v: &Value) -> String {
    let s = match v {
        Value::Null => "null".to_string(),
        Value::Bool(b) => format!("boolean {}", b),
        Value::Number(n) if n.is_f64() => format!("float {}", n),
        Value::Number(n) => format!("integer {}", n),
        Value::String(s) => format!("string {:?}", s),
        Value::Array(a) => format!("array of {} item(s)", a.len()),
        Value::Object(o) => format!("object with keys {:?}", o.keys().collect::<Vec<_>>()),
    };
    if s.len() > 80 {
        format!("{}...", &s[..s.char_indices().take_while(|(i, _)| *i < 77).last().map(|(i, c)| i + c.len_utf8()).unwrap_or(0)])
    } else {
        s
    }
}

fn abbrev(text: &str) -> String {
    if text.chars().count() <= 60 {
        text.to_string()
    } else {
        format!("{}...", text.chars().take(57).collect::<String>())
    }
}

impl Format {
    /// The canonical text.
    pub fn text(&self) -> &str {
        &self.text
    }

    /// True for the empty format ("no data").
    pub fn is_empty(&self) -> bool {
        self.root.is_none()
    }

    fn finish_error(&self, f: Fail) -> DataError {
        let mut path = f.path;
        path.reverse();
        let joined: String = path.concat();
        if joined.is_empty() {
            DataError(format!("{} (format {})", f.message, abbrev(&self.text)))
        } else {
            DataError(format!("at {}: {} (format {})", joined, f.message, abbrev(&self.text)))
        }
    }

    /// The bytes of `value`; a [`DataError`] naming the offending item if it does not fit.
    pub fn encode(&self, value: &Value) -> Result<Vec<u8>, DataError> {
        let mut out = Vec::new();
        self.encode_into(value, &mut out)?;
        Ok(out)
    }

    /// Append the bytes of `value` to `out`.
    pub fn encode_into(&self, value: &Value, out: &mut Vec<u8>) -> Result<(), DataError> {
        match self.root {
            None => {
                if value.is_null() {
                    Ok(())
                } else {
                    Err(DataError(format!("the empty format takes no data (null), got {}", show(value))))
                }
            }
            Some(r) => self.enc(r, value, out, 0).map_err(|f| self.finish_error(f)),
        }
    }

    /// The value encoded in `data` (all of it).
    pub fn decode(&self, data: &[u8]) -> Result<Value, DataError> {
        match self.root {
            None => {
                if data.is_empty() {
                    Ok(Value::Null)
                } else {
                    Err(DataError(format!("the empty format takes no data, got {} bytes", data.len())))
                }
            }
            Some(r) => {
                let mut at = 0usize;
                let v = self.dec(r, data, &mut at, 0).map_err(|f| self.finish_error(f))?;
                if at != data.len() {
                    let n = data.len() - at;
                    return Err(DataError(format!(
                        "{} trailing byte{} after the end of {} at offset {}",
                        n,
                        if n == 1 { "" } else { "s" },
                        abbrev(&self.text),
                        at
                    )));
                }
                Ok(v)
            }
        }
    }

    // -- encoding

    fn enc(&self, i: usize, v: &Value, out: &mut Vec<u8>, depth: usize) -> CResult<()> {
        if depth > MAX_DEPTH {
            return fail(format!("the value nests deeper than {} levels", MAX_DEPTH));
        }
        match &self.arena[i] {
            C::Placeholder => fail("internal error: unresolved format"),
            C::Prim(p) => enc_prim(*p, v, out),
            C::Enum(labels) => {
                let idx = match v {
                    Value::String(s) => match labels.iter().position(|l| l == s) {
                        Some(i) => i,
                        None => {
                            return fail(format!("{:?} is not a label of {{enum {}}}", s, labels.join(", ")));
                        }
                    },
                    Value::Number(n) if !n.is_f64() => match n.as_u64() {
                        Some(k) if (k as usize) < labels.len() => k as usize,
                        _ => return fail(format!("enum index {} out of range 0..{}", n, labels.len())),
                    },
                    other => return fail(format!("expected an enum label (string), got {}", show(other))),
                };
                out.extend_from_slice(&(idx as u32).to_le_bytes());
                Ok(())
            }
            C::Pointer(t) => {
                if v.is_null() {
                    out.push(0);
                    Ok(())
                } else {
                    out.push(1);
                    self.enc(*t, v, out, depth + 1)
                }
            }
            C::Fixed { elem, dims } => self.enc_array(*elem, dims, v, out, depth),
            C::Struct { fields, named } => {
                let vals: Vec<&Value> = if *named {
                    let obj = match v {
                        Value::Object(o) => o,
                        other => return fail(format!("expected an object (named struct), got {}", show(other))),
                    };
                    for k in obj.keys() {
                        if !fields.iter().any(|f| f.name.as_deref() == Some(k.as_str())) {
                            return fail(format!("unexpected field {:?}", k));
                        }
                    }
                    let mut vals = Vec::with_capacity(fields.len());
                    for f in fields {
                        let n = f.name.as_deref().unwrap_or("");
                        match obj.get(n) {
                            Some(x) => vals.push(x),
                            None => return fail(format!("missing field {:?}", n)),
                        }
                    }
                    vals
                } else {
                    let arr = match v {
                        Value::Array(a) => a,
                        other => return fail(format!("expected an array (positional struct), got {}", show(other))),
                    };
                    if arr.len() != fields.len() {
                        return fail(format!(
                            "expected {} field value(s) (positional struct), got {}",
                            fields.len(),
                            arr.len()
                        ));
                    }
                    arr.iter().collect()
                };
                for (k, f) in fields.iter().enumerate() {
                    let seg = || match &f.name {
                        Some(n) => format!(".{}", n),
                        None => format!("[{}]", k),
                    };
                    match &f.var_dims {
                        None => at(self.enc(f.ty, vals[k], out, depth + 1), seg)?,
                        Some(dims) => {
                            let mut counts = Vec::with_capacity(dims.len());
                            for &d in dims {
                                let c = match vals[d] {
                                    Value::Number(n) => n.as_i64().map(|x| x as i128).or(n.as_u64().map(|x| x as i128)),
                                    _ => None,
                                };
                                match c {
                                    Some(c) if c >= 0 => counts.push(c as usize),
                                    _ => {
                                        return at(
                                            fail(format!(
                                                "length field {} is {}, not a count",
                                                d + 1,
                                                show(vals[d])
                                            )),
                                            seg,
                                        )
                                    }
                                }
                            }
                            at(self.enc_var(f.ty, &counts, vals[k], out, depth + 1), seg)?
                        }
                    }
                }
                Ok(())
            }
        }
    }

    fn enc_array(&self, elem: usize, dims: &[usize], v: &Value, out: &mut Vec<u8>, depth: usize) -> CResult<()> {
        let arr = match v {
            Value::Array(a) => a,
            other => return fail(format!("expected an array of {}, got {}", dims[0], show(other))),
        };
        if arr.len() != dims[0] {
            return fail(format!("expected an array of {} item(s), got {}", dims[0], arr.len()));
        }
        for (k, x) in arr.iter().enumerate() {
            let r = if dims.len() > 1 {
                self.enc_array(elem, &dims[1..], x, out, depth + 1)
            } else {
                self.enc(elem, x, out, depth + 1)
            };
            at(r, || format!("[{}]", k))?;
        }
        Ok(())
    }

    fn enc_var(&self, elem: usize, counts: &[usize], v: &Value, out: &mut Vec<u8>, depth: usize) -> CResult<()> {
        let arr = match v {
            Value::Array(a) => a,
            other => return fail(format!("expected an array (variable array), got {}", show(other))),
        };
        if arr.len() != counts[0] {
            return fail(format!(
                "the variable array has {} item(s) but its length field says {}",
                arr.len(),
                counts[0]
            ));
        }
        for (k, x) in arr.iter().enumerate() {
            let r = if counts.len() > 1 {
                self.enc_var(elem, &counts[1..], x, out, depth + 1)
            } else {
                self.enc(elem, x, out, depth + 1)
            };
            at(r, || format!("[{}]", k))?;
        }
        Ok(())
    }

    // -- decoding

    fn dec(&self, i: usize, data: &[u8], at_: &mut usize, depth: usize) -> CResult<Value> {
        if depth > MAX_DEPTH {
            return fail(format!("the data nests deeper than {} levels", MAX_DEPTH));
        }
        match &self.arena[i] {
            C::Placeholder => fail("internal error: unresolved format"),
            C::Prim(p) => dec_prim(*p, data, at_),
            C::Enum(labels) => {
                let b = take(data, at_, 4, "enum")?;
                let idx = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
                match labels.get(idx) {
                    Some(l) => Ok(Value::String(l.clone())),
                    None => fail(format!(
                        "enum index {} at offset {} out of range (the enum has {} labels)",
                        idx,
                        *at_ - 4,
                        labels.len()
                    )),
                }
            }
            C::Pointer(t) => {
                let b = take(data, at_, 1, "pointer flag")?[0];
                match b {
                    0 => Ok(Value::Null),
                    1 => self.dec(*t, data, at_, depth + 1),
                    x => fail(format!("pointer flag {} at offset {} is neither 0 nor 1", x, *at_ - 1)),
                }
            }
            C::Fixed { elem, dims } => {
                let total: usize = dims.iter().product();
                self.check_room(*elem, total as u128, data, *at_)?;
                self.dec_array(*elem, dims, data, at_, depth)
            }
            C::Struct { fields, named } => {
                let mut vals: Vec<Value> = Vec::with_capacity(fields.len());
                for (k, f) in fields.iter().enumerate() {
                    let seg = || match &f.name {
                        Some(n) => format!(".{}", n),
                        None => format!("[{}]", k),
                    };
                    let v = match &f.var_dims {
                        None => at(self.dec(f.ty, data, at_, depth + 1), seg)?,
                        Some(dims) => {
                            let mut counts = Vec::with_capacity(dims.len());
                            let mut total: u128 = 1;
                            for &d in dims {
                                let c: i128 = match &vals[d] {
                                    Value::Number(n) => {
                                        n.as_i64().map(|x| x as i128).or(n.as_u64().map(|x| x as i128)).unwrap_or(-1)
                                    }
                                    _ => -1,
                                };
                                if c < 0 {
                                    return at(fail(format!("negative length {} in field {}", c, d + 1)), seg);
                                }
                                total = total.saturating_mul(c as u128);
                                counts.push(c as u128);
                            }
                            at(self.check_room(f.ty, total, data, *at_), seg)?;
                            if total == 0 {
                                // No elements, but the leading dimensions still build lists:
                                // refuse (2^64-1, 0) instead of building 2^64 empty lists.
                                let mut lists: u128 = 1;
                                for c in counts.iter().take_while(|c| **c > 0) {
                                    lists = lists.saturating_mul(*c);
                                }
                                if counts.len() > 1 && lists > MAX_EMPTY_LISTS as u128 {
                                    return at(
                                        fail(format!(
                                            "lengths {:?} make {} empty lists, more than {} this decoder builds",
                                            counts, lists, MAX_EMPTY_LISTS
                                        )),
                                        seg,
                                    );
                                }
                            }
                            // Fits in the input, so every count fits a usize.
                            let counts: Vec<usize> = counts.iter().map(|c| *c as usize).collect();
                            at(self.dec_array(f.ty, &counts, data, at_, depth + 1), seg)?
                        }
                    };
                    vals.push(v);
                }
                if *named {
                    let mut m = Map::with_capacity(fields.len());
                    for (f, v) in fields.iter().zip(vals) {
                        m.insert(f.name.clone().unwrap_or_default(), v);
                    }
                    Ok(Value::Object(m))
                } else {
                    Ok(Value::Array(vals))
                }
            }
        }
    }

    /// Refuse element counts whose minimum encoded size exceeds the bytes left
    /// (before allocating anything for them).
    fn check_room(&self, elem: usize, count: u128, data: &[u8], at_: usize) -> CResult<()> {
        let need = count.saturating_mul(self.min[elem].max(1) as u128);
        let left = (data.len() - at_) as u128;
        if count > 0 && need > left {
            return fail(format!(
                "{} element(s) need at least {} bytes, only {} left at offset {}",
                count, need, left, at_
            ));
        }
        Ok(())
    }

    fn dec_array(&self, elem: usize, dims: &[usize], data: &[u8], at_: &mut usize, depth: usize) -> CResult<Value> {
        let mut items = Vec::with_capacity(dims[0]);
        for k in 0..dims[0] {
            let r = if dims.len() > 1 {
                self.dec_array(elem, &dims[1..], data, at_, depth + 1)
            } else {
                self.dec(elem, data, at_, depth + 1)
            };
            items.push(at(r, || format!("[{}]", k))?);
        }
        Ok(Value::Array(items))
    }
}

fn take<'d>(data: &'d [u8], at_: &mut usize, n: usize, what: &str) -> CResult<&'d [u8]> {
    if data.len() - *at_ < n {
        return fail(format!(
            "truncated: {} needs {} byte(s) at offset {}, only {} left",
            what,
            n,
            *at_,
            data.len() - *at_
        ));
    }
    let s = &data[*at_..*at_ + n];
    *at_ += n;
    Ok(s)
}

fn int_of(v: &Value) -> Option<i128> {
    match v {
        Value::Number(n) if !n.is_f64() => n.as_i64().map(|x| x as i128).or(n.as_u64().map(|x| x as i128)),
        _ => None,
    }
}

fn enc_prim(p: Prim, v: &Value, out: &mut Vec<u8>) -> CResult<()> {
    match p {
        Prim::Byte | Prim::UByte | Prim::Short | Prim::UShort | Prim::Int | Prim::UInt | Prim::Long | Prim::ULong => {
            let x = match int_of(v) {
                Some(x) => x,
                None => return fail(format!("expected an integer ({}), got {}", p.name(), show(v))),
            };
            let (lo, hi) = p.range();
            if x < lo || x > hi {
                return fail(format!("{} is out of range for {} ({}..{})", x, p.name(), lo, hi));
            }
            match p {
                Prim::Byte => out.push(x as i8 as u8),
                Prim::UByte => out.push(x as u8),
                Prim::Short => out.extend_from_slice(&(x as i16).to_le_bytes()),
                Prim::UShort => out.extend_from_slice(&(x as u16).to_le_bytes()),
                Prim::Int => out.extend_from_slice(&(x as i32).to_le_bytes()),
                Prim::UInt => out.extend_from_slice(&(x as u32).to_le_bytes()),
                Prim::Long => out.extend_from_slice(&(x as i64).to_le_bytes()),
                _ => out.extend_from_slice(&(x as u64).to_le_bytes()),
            }
            Ok(())
        }
        Prim::Float | Prim::Double => {
            let x = match v {
                Value::Number(n) => match n.as_f64() {
                    Some(x) => x,
                    None => return fail(format!("expected a number ({}), got {}", p.name(), show(v))),
                },
                _ => return fail(format!("expected a number ({}), got {}", p.name(), show(v))),
            };
            if p == Prim::Float {
                let f = x as f32;
                if f.is_infinite() && x.is_finite() {
                    return fail(format!("{} is too large for float", x));
                }
                out.extend_from_slice(&f.to_le_bytes());
            } else {
                out.extend_from_slice(&x.to_le_bytes());
            }
            Ok(())
        }
        Prim::Boolean => match v {
            Value::Bool(b) => {
                out.push(*b as u8);
                Ok(())
            }
            _ => fail(format!("expected a boolean, got {}", show(v))),
        },
        Prim::Char => match v {
            Value::String(s) => {
                let mut cs = s.chars();
                match (cs.next(), cs.next()) {
                    (Some(c), None) if (c as u32) < 256 => {
                        out.push(c as u32 as u8);
                        Ok(())
                    }
                    (Some(c), None) => fail(format!("char {:?} has code point {} (a char must be < 256)", c, c as u32)),
                    _ => fail(format!("expected a 1-character string (char), got {}", show(v))),
                }
            }
            _ => fail(format!("expected a 1-character string (char), got {}", show(v))),
        },
        Prim::String => match v {
            Value::String(s) => {
                if s.len() > u32::MAX as usize {
                    return fail(format!("a string of {} bytes is longer than 2^32-1", s.len()));
                }
                out.extend_from_slice(&(s.len() as u32).to_le_bytes());
                out.extend_from_slice(s.as_bytes());
                Ok(())
            }
            _ => fail(format!("expected a string, got {}", show(v))),
        },
    }
}

fn float_value(x: f64, at_: usize) -> CResult<Value> {
    match Number::from_f64(x) {
        Some(n) => Ok(Value::Number(n)),
        None => fail(format!(
            "{} at offset {} cannot be represented as a JSON value",
            x, at_
        )),
    }
}

fn dec_prim(p: Prim, data: &[u8], at_: &mut usize) -> CResult<Value> {
    let start = *at_;
    let b = take(data, at_, p.size(), p.name())?;
    Ok(match p {
        Prim::Char => Value::String(char::from(b[0]).to_string()),
        Prim::Byte => Value::from(b[0] as i8 as i64),
        Prim::UByte => Value::from(b[0] as u64),
        Prim::Short => Value::from(i16::from_le_bytes([b[0], b[1]]) as i64),
        Prim::UShort => Value::from(u16::from_le_bytes([b[0], b[1]]) as u64),
        Prim::Int => Value::from(i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as i64),
        Prim::UInt => Value::from(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as u64),
        Prim::Long => Value::from(i64::from_le_bytes(b.try_into().unwrap())),
        Prim::ULong => Value::from(u64::from_le_bytes(b.try_into().unwrap())),
        Prim::Float => return float_value(f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64, start),
        Prim::Double => return float_value(f64::from_le_bytes(b.try_into().unwrap()), start),
        Prim::Boolean => match b[0] {
            0 => Value::Bool(false),
            1 => Value::Bool(true),
            x => return fail(format!("boolean byte {} at offset {} is neither 0 nor 1", x, start)),
        },
        Prim::String => {
            let n = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
            let s = take(data, at_, n, "string")?;
            match std::str::from_utf8(s) {
                Ok(s) => Value::String(s.to_string()),
                Err(e) => return fail(format!("string at offset {} is not valid UTF-8: {}", start, e)),
            }
        }
    })
}

/// Compile `text` against an empty registry (no named formats).
pub fn compile(text: &str) -> Result<Arc<Format>, FormatError> {
    Registry::new().compile(text)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn canonical_texts() {
        assert_eq!(canonical_text(" {x:double ,y : double}").unwrap(), "{x: double, y: double}");
        assert_eq!(canonical_text("[int : 2 , 3]").unwrap(), "[int:2,3]");
        assert_eq!(canonical_text("{ int , < Point : 1 > }").unwrap(), "{int, <Point:1>}");
        assert_eq!(canonical_text("*{ enum A ,B}").unwrap(), "*{enum A, B}");
        assert_eq!(canonical_text("  ").unwrap(), "");
    }

    #[test]
    fn cycle_without_pointer() {
        let mut r = Registry::new();
        r.define("A", "{int, B}").unwrap();
        let e = r.define("B", "{x: A}").unwrap_err();
        assert_eq!(e.position, Some(6), "{e}");
        assert_eq!(e.text, "{int, B}");
        assert!(!r.contains("B"));
        r.define("B", "{x: *A}").unwrap();
        r.compile("A").unwrap();
    }

    #[test]
    fn pointer_to_named_pointer() {
        let mut r = Registry::new();
        r.define("P", "*int").unwrap();
        let e = r.compile("{int, *P}").unwrap_err();
        assert_eq!(e.position, Some(7));
    }

    #[test]
    fn redefine() {
        let mut r = Registry::new();
        r.define("P", "{x: int}").unwrap();
        r.define("P", " { x : int } ").unwrap();
        assert!(r.define("P", "{y: int}").is_err());
        assert!(r.define("int", "double").is_err());
    }

    #[test]
    fn huge_length_fails_cleanly() {
        let f = compile("{ulong, <[double:1000]:1>}").unwrap();
        let mut b = u64::MAX.to_le_bytes().to_vec();
        b.extend_from_slice(&[0; 16]);
        assert!(f.decode(&b).is_err());
    }

    #[test]
    fn zero_columns_with_huge_rows_fail_cleanly() {
        let f = compile("{ulong, ulong, <int:1,2>}").unwrap();
        let mut b = u64::MAX.to_le_bytes().to_vec();
        b.extend_from_slice(&0u64.to_le_bytes());
        assert!(f.decode(&b).unwrap_err().0.contains("empty lists"));
        let mut b = 3u64.to_le_bytes().to_vec();
        b.extend_from_slice(&0u64.to_le_bytes());
        assert_eq!(f.decode(&b).unwrap(), json!([3, 0, [[], [], []]]));
        let mut b = 0u64.to_le_bytes().to_vec();
        b.extend_from_slice(&u64::MAX.to_le_bytes());
        assert_eq!(f.decode(&b).unwrap(), json!([0, u64::MAX, []]));
    }

    #[test]
    fn float_overflow() {
        let f = compile("float").unwrap();
        assert!(f.encode(&json!(1e39)).is_err());
        assert_eq!(f.encode(&json!(0.1)).unwrap(), 0.1f32.to_le_bytes().to_vec());
        let nan = f32::NAN.to_le_bytes();
        assert!(f.decode(&nan).is_err());
    }

    #[test]
    fn deep_recursion_is_an_error() {
        let mut r = Registry::new();
        r.define("List", "{int, *List}").unwrap();
        let f = r.compile("List").unwrap();
        let mut b = Vec::new();
        for _ in 0..100_000 {
            b.extend_from_slice(&[1, 0, 0, 0, 1]);
        }
        b.extend_from_slice(&[1, 0, 0, 0, 0]);
        let e = f.decode(&b).unwrap_err();
        assert!(e.0.contains("deeper"), "{e}");
    }
}
