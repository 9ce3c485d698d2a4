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
use std::sync::{Arc, OnceLock};

use serde_json::{Map, Number, Value};

// ------------------------------------------------------------------------- limits
//
// A format must do bounded work: central compiles every format a module registers and
// checks every message body against it. The same limits, with the same values, are in
// modules/format_limits.py; modules/vectors/README.md ("Limits") is the contract and
// vectors.json holds formats every implementation refuses. Each is checked before
// anything proportional to the limited quantity is allocated.

/// Characters (code points) of one format text, whitespace included.
pub const MAX_TEXT_LENGTH: usize = 65536;

/// Nesting depth: the structs, arrays, pointers and names on the path from the top of a
/// format to any of its types, inclusive, with names replaced by their definitions (a
/// name and the root of its definition both count; primitives and enums do not).
pub const MAX_NESTING: usize = 32;

/// Fields of one struct.
pub const MAX_FIELDS: usize = 1024;

/// Labels of one enum.
pub const MAX_LABELS: usize = 4096;

/// Dimensions of one array (fixed or variable).
pub const MAX_DIMENSIONS: usize = 16;

/// Elements of one fixed array (the product of its dimensions).
pub const MAX_ARRAY_ELEMENTS: u64 = 1 << 24;

/// Types of a format once every name is replaced by its definition (each primitive,
/// enum, struct, array, pointer and name counts one; a name used recursively counts one
/// and is not expanded again): no exponential expansion through names.
pub const MAX_NODES: usize = 65536;

/// The fewest bytes a value of any type of a format may take (16 MiB, central's default
/// payload limit: a type that needs more could never be sent).
pub const MAX_MIN_SIZE: u64 = 16 << 20;

/// Lists without elements (an empty variable array, or the rows of a multi-dimensional
/// one with a zero length) cost no input bytes: one decode may build at most
/// `EMPTY_LISTS_FREE + data.len()` of them.
pub const EMPTY_LISTS_FREE: u64 = 65536;

/// Largest element count of one fixed array (kept for old users: [`MAX_ARRAY_ELEMENTS`]).
pub const MAX_DIMENSION: u64 = MAX_ARRAY_ELEMENTS;

/// Deepest nesting of values the codec follows (recursive formats such as lists).
pub const MAX_DEPTH: usize = 1000;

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
            // a text over the length limit is shown by its start only
            Some(p) if self.text.len() > MAX_TEXT_LENGTH => write!(
                f,
                "{} at position {} in format {:?}",
                self.message,
                p,
                format!("{}...", self.text.chars().take(40).collect::<String>())
            ),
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

/// A parsed type; `pos` is the offset of its first character in its text.
#[derive(Debug, Clone)]
enum Node {
    Prim(Prim, usize),
    Ref(String, usize),
    Struct { fields: Vec<Field>, named: bool, pos: usize },
    Enum { labels: Vec<String>, pos: usize },
    Fixed { elem: Box<Node>, dims: Vec<u64>, pos: usize },
    Var { elem: Box<Node>, dims: Vec<Dim>, pos: usize },
    Pointer { target: Box<Node>, pos: usize },
}

impl Node {
    fn pos(&self) -> usize {
        match self {
            Node::Prim(_, p) | Node::Ref(_, p) => *p,
            Node::Struct { pos, .. }
            | Node::Enum { pos, .. }
            | Node::Fixed { pos, .. }
            | Node::Var { pos, .. }
            | Node::Pointer { pos, .. } => *pos,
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
        Node::Enum { labels, .. } => {
            out.push_str("{enum ");
            out.push_str(&labels.join(", "));
            out.push('}');
        }
        Node::Fixed { elem, dims, .. } => {
            out.push('[');
            write_canonical(elem, out);
            out.push(':');
            out.push_str(&dims.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(","));
            out.push(']');
        }
        Node::Var { elem, dims, .. } => {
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
        Node::Pointer { target, .. } => {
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

/// The fields of the struct being parsed, for the dimensions of its variable arrays.
struct Scope {
    fields: Vec<Field>,
    index: HashMap<String, usize>, // field name -> 0-based index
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

    /// A struct, array, pointer or name at nesting `level`: error if deeper than
    /// MAX_NESTING (so the recursion of the parser is that deep at most).
    fn enter(&self, level: usize, what: &str, pos: usize) -> PResult<()> {
        if level > MAX_NESTING {
            return Err(self.error(
                format!(
                    "{} is nested {} levels deep, deeper than the limit of {} levels (MAX_NESTING)",
                    what, level, MAX_NESTING
                ),
                pos,
            ));
        }
        Ok(())
    }

    fn parse(&mut self) -> PResult<Node> {
        let node = self.ty(None, 1)?;
        let t = self.peek(0)?;
        if t.tok != Tok::End {
            return Err(self.error(format!("unexpected {} after the end of the format", describe(&t.tok)), t.pos));
        }
        Ok(node)
    }

    /// One type at nesting `level` (1 at the top); `scope` holds the earlier fields of
    /// the enclosing struct when this type is directly a struct field (the only place a
    /// variable array may be).
    fn ty(&mut self, scope: Option<&Scope>, level: usize) -> PResult<Node> {
        let t = self.peek(0)?.clone();
        match &t.tok {
            Tok::Ident(name) => {
                if let Some(p) = Prim::from_name(name) {
                    self.next()?;
                    return Ok(Node::Prim(p, t.pos));
                }
                if name == "enum" {
                    return Err(self.error("'enum' must come right after '{'", t.pos));
                }
                self.enter(level, &format!("name {:?}", name), t.pos)?;
                self.next()?;
                Ok(Node::Ref(name.clone(), t.pos))
            }
            Tok::Punct('{') => self.structure(level),
            Tok::Punct('[') => self.fixed_array(level),
            Tok::Punct('*') => {
                self.enter(level, "a pointer", t.pos)?;
                self.next()?;
                if self.is_punct('*', 0)? {
                    let p = self.peek(0)?.pos;
                    return Err(self.error("a pointer to a pointer is not allowed (None would be ambiguous)", p));
                }
                let target = self.ty(None, level + 1)?;
                Ok(Node::Pointer { target: Box::new(target), pos: t.pos })
            }
            Tok::Punct('<') => match scope {
                None => Err(self.error("a variable array must be directly a field of a struct", t.pos)),
                Some(s) => self.var_array(s, level),
            },
            other => Err(self.error(format!("expected a type, found {}", describe(other)), t.pos)),
        }
    }

    fn structure(&mut self, level: usize) -> PResult<Node> {
        let open = self.peek(0)?.pos; // "{"
        let first = self.peek(1)?.clone();
        if first.tok == Tok::Ident("enum".into()) && !self.is_punct(':', 2)? {
            self.next()?;
            return self.enumeration(open);
        }
        self.enter(level, "a struct", open)?;
        self.next()?;
        if self.is_punct('}', 0)? {
            let p = self.peek(0)?.pos;
            return Err(self.error("a struct needs at least one field", p));
        }
        let mut scope = Scope { fields: Vec::new(), index: HashMap::new() };
        let mut named: Option<bool> = None;
        loop {
            let start = self.peek(0)?.clone();
            if scope.fields.len() == MAX_FIELDS {
                return Err(self.error(
                    format!(
                        "a struct with more than {} fields: field {} exceeds the limit of {} fields per struct (MAX_FIELDS)",
                        MAX_FIELDS,
                        MAX_FIELDS + 1,
                        MAX_FIELDS
                    ),
                    start.pos,
                ));
            }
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
                    if scope.index.contains_key(n) {
                        return Err(self.error(format!("duplicate field name {:?}", n), start.pos));
                    }
                    name = Some(n.clone());
                }
                self.next()?;
                self.next()?; // ":"
            }
            let ty = self.ty(Some(&scope), level + 1)?;
            if let Some(n) = &name {
                scope.index.insert(n.clone(), scope.fields.len());
            }
            scope.fields.push(Field { name, ty, pos: start.pos });
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('}', "',' or '}'")?;
            return Ok(Node::Struct { fields: scope.fields, named: named.unwrap_or(false), pos: open });
        }
    }

    fn enumeration(&mut self, pos: usize) -> PResult<Node> {
        self.next()?; // "enum"
        let mut labels: Vec<String> = Vec::new();
        let mut seen: HashSet<String> = HashSet::new();
        loop {
            let t = self.peek(0)?.clone();
            let label = match &t.tok {
                Tok::Ident(s) => s.clone(),
                other => return Err(self.error(format!("expected an enum label, found {}", describe(other)), t.pos)),
            };
            if labels.len() == MAX_LABELS {
                return Err(self.error(
                    format!(
                        "an enum with more than {} labels: label {} exceeds the limit of {} labels per enum (MAX_LABELS)",
                        MAX_LABELS,
                        MAX_LABELS + 1,
                        MAX_LABELS
                    ),
                    t.pos,
                ));
            }
            if !seen.insert(label.clone()) {
                return Err(self.error(format!("duplicate enum label {:?}", label), t.pos));
            }
            labels.push(label);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('}', "',' or '}'")?;
            return Ok(Node::Enum { labels, pos });
        }
    }

    fn too_many_dimensions(&self, pos: usize) -> FormatError {
        self.error(
            format!(
                "an array with more than {} dimensions: dimension {} exceeds the limit of {} dimensions per array (MAX_DIMENSIONS)",
                MAX_DIMENSIONS,
                MAX_DIMENSIONS + 1,
                MAX_DIMENSIONS
            ),
            pos,
        )
    }

    fn fixed_array(&mut self, level: usize) -> PResult<Node> {
        let open = self.peek(0)?.pos; // "["
        self.enter(level, "an array", open)?;
        self.next()?;
        let elem = self.ty(None, level + 1)?;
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
            if dims.len() == MAX_DIMENSIONS {
                return Err(self.too_many_dimensions(t.pos));
            }
            if value < 1 {
                return Err(self.error("an array dimension must be at least 1", t.pos));
            }
            total = total.saturating_mul(value);
            if total > MAX_ARRAY_ELEMENTS {
                let shown = if total == u64::MAX { "more than 10**18".to_string() } else { total.to_string() };
                return Err(self.error(
                    format!(
                        "a fixed array of {} elements exceeds the limit of {} elements per fixed array (MAX_ARRAY_ELEMENTS)",
                        shown, MAX_ARRAY_ELEMENTS
                    ),
                    t.pos,
                ));
            }
            dims.push(value);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct(']', "',' or ']'")?;
            return Ok(Node::Fixed { elem: Box::new(elem), dims, pos: open });
        }
    }

    fn var_array(&mut self, scope: &Scope, level: usize) -> PResult<Node> {
        let open = self.peek(0)?.pos; // "<"
        self.enter(level, "an array", open)?;
        self.next()?;
        let elem = self.ty(None, level + 1)?;
        self.expect_punct(':', "':' and the length field(s)")?;
        let mut dims = Vec::new();
        loop {
            let t = self.peek(0)?.clone();
            if dims.len() == MAX_DIMENSIONS && matches!(t.tok, Tok::Int(_) | Tok::Ident(_)) {
                return Err(self.too_many_dimensions(t.pos));
            }
            dims.push(self.dim(&t, scope)?);
            self.next()?;
            if self.is_punct(',', 0)? {
                self.next()?;
                continue;
            }
            self.expect_punct('>', "',' or '>'")?;
            return Ok(Node::Var { elem: Box::new(elem), dims, pos: open });
        }
    }

    fn dim(&self, t: &Token, scope: &Scope) -> PResult<Dim> {
        let fields = &scope.fields;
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
                match scope.index.get(name) {
                    Some(&i) => (DimRef::Name(name.clone()), i),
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

/// The error for a format text longer than MAX_TEXT_LENGTH (its Display shows only the
/// start of the text).
fn text_too_long(text: &str, chars: usize) -> FormatError {
    FormatError {
        message: format!(
            "a format text of {} characters is longer than the limit of {} characters (MAX_TEXT_LENGTH)",
            chars, MAX_TEXT_LENGTH
        ),
        text: text.to_string(),
        position: Some(MAX_TEXT_LENGTH),
    }
}

fn parse(text: &str) -> PResult<Option<Node>> {
    if text.len() > MAX_TEXT_LENGTH {
        let chars = text.chars().count();
        if chars > MAX_TEXT_LENGTH {
            return Err(text_too_long(text, chars));
        }
    }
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
    /// Remembered expansions of names (see `Expansion`).
    expanded: HashMap<String, Expanded>,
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
        // as if compiled by its name: the name itself is one node and one level
        let walked = Expansion::new(&self.defs, &mut self.expanded, text, Some(name)).walk(
            &self.defs[name].tree,
            1,
            1,
            Some(name),
        );
        let checked = walked.and_then(|_| Checker::new(self, true).check_name(name));
        if let Err(e) = checked {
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
            None => Arc::new(Format {
                text: canon.clone(),
                arena: Vec::new(),
                root: None,
                min: Vec::new(),
                columns: Vec::new(),
            }),
            Some(tree) => {
                Expansion::new(&self.defs, &mut self.expanded, text, None).walk(&tree, 0, 0, None)?;
                let mut ck = Checker::new(self, false);
                ck.check_tree(&tree, text)?;
                let done: Vec<String> = ck.color.keys().cloned().collect();
                self.valid.extend(done);
                let mut b = Builder { reg: self, arena: Vec::new(), named: HashMap::new() };
                let root = b.build(&tree);
                let arena = b.arena;
                let min = min_sizes(&arena);
                let columns = (0..arena.len()).map(|_| OnceLock::new()).collect();
                Arc::new(Format { text: canon.clone(), arena, root: Some(root), min, columns })
            }
        };
        self.cache.insert(canon, f.clone());
        self.cache.insert(text.to_string(), f.clone());
        Ok(f)
    }
}

/// What expanding a name gave: (nodes, depth, minimum size); see `Expansion`.
type Expanded = (usize, usize, u64);

/// "No recursion was cut": above every index of `Expansion::open`.
const NO_CUT: i64 = i64::MAX;

/// The limits that need the registry, checked on the format with every name replaced by
/// its definition, before anything else looks at it: the number of types (MAX_NODES),
/// the nesting depth through names (MAX_NESTING), and the minimum encoded size of every
/// type (MAX_MIN_SIZE).
///
/// The rule is a depth-first walk, left to right, over the expanded tree: a name already
/// under expansion (recursion, under a pointer) and an undefined name (allowed while
/// defining) count one node and one level and are not expanded. The first node past a
/// limit is the error. The walk stops there, so its work is bounded however names
/// multiply, and its recursion by MAX_NESTING.
///
/// The same walk, faster: the result of expanding a name is remembered in the registry
/// when the expansion met no undefined name and no recursion to the name itself or to a
/// name opened before it (such an expansion is the same wherever the name is used). A
/// remembered name that would not fit where it is used is walked again, so the error is
/// the same as without remembering. Exactly the walk of modules/formats.py.
///
/// Errors are located in `text` (the compiled format or the definition being defined):
/// at the offending type when it is written there, else at the name in `text` through
/// which it was reached.
struct Expansion<'r> {
    defs: &'r HashMap<String, Definition>,
    memo: &'r mut HashMap<String, Expanded>,
    text: &'r str,
    owner: Option<&'r str>,
    count: usize,
    deepest: usize,
    open: HashMap<String, usize>, // names being expanded -> their index on the path
    via: Option<(String, usize)>, // the name in `text` being expanded, and its position
}

impl<'r> Expansion<'r> {
    fn new(
        defs: &'r HashMap<String, Definition>,
        memo: &'r mut HashMap<String, Expanded>,
        text: &'r str,
        owner: Option<&'r str>,
    ) -> Self {
        Expansion { defs, memo, text, owner, count: 0, deepest: 0, open: HashMap::new(), via: None }
    }

    fn error(&self, message: String, node: &Node) -> FormatError {
        let (pos, message) = match &self.via {
            Some((name, pos)) => (*pos, format!("{} (through format {:?})", message, name)),
            None => (node.pos(), message),
        };
        let message = match self.owner {
            Some(o) => format!("in format {:?}: {}", o, message),
            None => message,
        };
        FormatError { message, text: self.text.to_string(), position: Some(pos) }
    }

    /// Walk the tree of `node`, a root with `count` nodes and `level` levels above it
    /// already (the definition of `name`, if given).
    fn walk(mut self, node: &Node, count: usize, level: usize, name: Option<&str>) -> PResult<()> {
        self.count = count;
        if let Some(n) = name {
            self.open.insert(n.to_string(), 0);
        }
        self.visit(node, level).map(|_| ())
    }

    /// (minimum encoded size of `node`, whose parent is at nesting `level`; the lowest
    /// index in `open` of a name a recursion was cut at, -1 for an undefined name, else
    /// NO_CUT).
    fn visit(&mut self, node: &Node, level: usize) -> PResult<(u64, i64)> {
        self.count += 1;
        if self.count > MAX_NODES {
            return Err(self.error(
                format!(
                    "the format has {} types with its names expanded, more than the limit of {} (MAX_NODES)",
                    self.count, MAX_NODES
                ),
                node,
            ));
        }
        match node {
            Node::Prim(p, _) => return Ok((p.size() as u64, NO_CUT)),
            Node::Enum { .. } => return Ok((4, NO_CUT)),
            _ => {}
        }
        let here = level + 1;
        if here > MAX_NESTING {
            return Err(self.error(
                format!(
                    "the format is nested {} levels deep with its names expanded, deeper than the limit of {} levels (MAX_NESTING)",
                    here, MAX_NESTING
                ),
                node,
            ));
        }
        self.deepest = self.deepest.max(here);
        let (size, cut) = match node {
            Node::Ref(name, pos) => return self.name(name, *pos, level),
            Node::Struct { fields, .. } => {
                let (mut size, mut cut) = (0u64, NO_CUT);
                for f in fields {
                    let (m, c) = self.visit(&f.ty, here)?;
                    cut = cut.min(c);
                    if !matches!(f.ty, Node::Var { .. }) {
                        size = size.saturating_add(m);
                    }
                }
                (size, cut)
            }
            Node::Fixed { elem, dims, .. } => {
                let n = dims.iter().fold(1u64, |a, d| a.saturating_mul(*d));
                let (m, cut) = self.visit(elem, here)?;
                (n.saturating_mul(m), cut)
            }
            Node::Var { elem, .. } => return Ok((0, self.visit(elem, here)?.1)),
            Node::Pointer { target, .. } => return Ok((1, self.visit(target, here)?.1)),
            Node::Prim(..) | Node::Enum { .. } => unreachable!(),
        };
        if size > MAX_MIN_SIZE {
            return Err(self.error(
                format!(
                    "{} takes at least {} bytes, more than the limit of {} bytes (MAX_MIN_SIZE: central's largest payload; it could never be sent)",
                    abbrev(&canonical(Some(node))),
                    size,
                    MAX_MIN_SIZE
                ),
                node,
            ));
        }
        Ok((size, cut))
    }

    /// A name at nesting `level + 1`, already counted: expand it (or not).
    fn name(&mut self, name: &str, pos: usize, level: usize) -> PResult<(u64, i64)> {
        let defs = self.defs;
        let d = match defs.get(name) {
            None => return Ok((0, -1)),
            Some(d) => d,
        };
        if let Some(&i) = self.open.get(name) {
            return Ok((0, i as i64));
        }
        if let Some(&(nodes, depth, size)) = self.memo.get(name) {
            if self.count - 1 + nodes <= MAX_NODES && level + depth <= MAX_NESTING {
                self.count += nodes - 1;
                self.deepest = self.deepest.max(level + depth);
                return Ok((size, NO_CUT));
            }
        }
        let top = self.via.is_none();
        if top {
            self.via = Some((name.to_string(), pos));
        }
        let index = self.open.len();
        self.open.insert(name.to_string(), index);
        let (start, deepest) = (self.count - 1, self.deepest);
        self.deepest = level + 1;
        let (size, cut) = self.visit(&d.tree, level + 1)?;
        self.open.remove(name);
        if cut > index as i64 {
            self.memo.insert(name.to_string(), (self.count - start, self.deepest - level, size));
        }
        self.deepest = self.deepest.max(deepest);
        if top {
            self.via = None;
        }
        Ok((size, if cut < index as i64 { cut } else { NO_CUT }))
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
            Node::Pointer { target, .. } => {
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
            Node::Struct { fields, named, .. } => {
                let mut cf = Vec::with_capacity(fields.len());
                for f in fields {
                    match &f.ty {
                        Node::Var { elem, dims, .. } => {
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
            Node::Enum { labels, .. } => self.push(C::Enum(labels.clone())),
            Node::Fixed { elem, dims, .. } => {
                let e = self.build(elem);
                self.push(C::Fixed { elem: e, dims: dims.iter().map(|d| *d as usize).collect() })
            }
            Node::Pointer { target, .. } => {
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
    /// Per arena node, made when first needed: the booleans, floats and enums of a
    /// small fixed-size type, for checking many of them at once (`check_columns`).
    columns: Vec<OnceLock<Option<Vec<Col>>>>,
}

/// A byte offset in a fixed-size value whose bytes are not all valid.
#[derive(Debug, Clone, Copy)]
enum Col {
    Bool(usize),
    F32(usize),
    F64(usize),
    Enum(usize, usize), // offset, labels
}

/// Most items (primitives and enums) of a fixed-size element checked column by column.
const COLUMN_ITEMS: usize = 4096;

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
        self.decode_with(data, true, true)
    }

    /// `Ok` exactly when [`decode`](Self::decode) would succeed, with the same error
    /// otherwise, but building no values: it allocates nothing in proportion to `data`
    /// (a 16 MiB array of bytes decodes to 16 Mi `Value`s, 512 MiB).
    pub fn check(&self, data: &[u8]) -> Result<(), DataError> {
        self.decode_with(data, false, true).map(|_| ())
    }

    /// `Ok` exactly when `data` is a valid byte stream of this format by the rules of
    /// modules/vectors/README.md §2 (what Python's `Format.check` and central accept),
    /// building no values: unlike [`check`](Self::check), a NaN or infinite `float` or
    /// `double` is valid (it is only [`decode`](Self::decode) to JSON that cannot hold
    /// one; [`decode_typed`](Self::decode_typed) can). An array of integers, floats or
    /// chars, of any dimensions, costs a bounds check only, however long it is; arrays
    /// of booleans and enums are checked element by element, in a tight loop. This is
    /// the check for a relay such as central's fast lane.
    pub fn validate(&self, data: &[u8]) -> Result<(), DataError> {
        self.decode_with(data, false, false).map(|_| ())
    }

    fn decode_with(&self, data: &[u8], build: bool, json: bool) -> Result<Value, DataError> {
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
                let mut cx = Ctx { lists_left: EMPTY_LISTS_FREE as u128 + data.len() as u128, build, json };
                let v = self.dec(r, data, &mut at, 0, &mut cx).map_err(|f| self.finish_error(f))?;
                self.trailing(data, at)?;
                Ok(v)
            }
        }
    }

    fn trailing(&self, data: &[u8], at: usize) -> Result<(), DataError> {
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
        Ok(())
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

    // Every level of the value is a call: the error texts live in the helpers below, so
    // that this frame stays small (a debug build follows MAX_DEPTH levels on 2 MiB).
    fn dec(&self, i: usize, data: &[u8], at_: &mut usize, depth: usize, cx: &mut Ctx) -> CResult<Value> {
        if depth > MAX_DEPTH {
            return too_deep();
        }
        match &self.arena[i] {
            C::Placeholder => fail("internal error: unresolved format"),
            C::Prim(p) => dec_prim(*p, data, at_, cx.build, cx.json),
            C::Enum(labels) => dec_enum(labels, data, at_, cx.build),
            C::Pointer(t) => match take(data, at_, 1, "pointer flag")?[0] {
                0 => Ok(Value::Null),
                1 => self.dec(*t, data, at_, depth + 1, cx),
                x => bad_flag(x, *at_ - 1),
            },
            C::Fixed { elem, dims } => {
                self.check_room(*elem, dims.iter().product::<usize>() as u128, data, *at_)?;
                self.dec_array(*elem, dims, data, at_, depth, cx)
            }
            C::Struct { fields, named } => self.dec_struct(fields, *named, data, at_, depth, cx),
        }
    }

    // Kept out of `dec` so that its frame, one per level of recursion, stays small.
    #[inline(never)]
    fn dec_struct(
        &self,
        fields: &[CField],
        named: bool,
        data: &[u8],
        at_: &mut usize,
        depth: usize,
        cx: &mut Ctx,
    ) -> CResult<Value> {
        // the values of the fields (when only checking: the integers, which variable
        // arrays take their lengths from, and nulls)
        let mut vals: Vec<Value> = Vec::with_capacity(fields.len());
        for (k, f) in fields.iter().enumerate() {
            let seg = || match &f.name {
                Some(n) => format!(".{}", n),
                None => format!("[{}]", k),
            };
            let v = match &f.var_dims {
                None => at(self.dec(f.ty, data, at_, depth + 1, cx), seg)?,
                Some(dims) => {
                    let counts = at(self.var_counts(f.ty, dims, &vals, data, *at_, cx), seg)?;
                    at(self.dec_array(f.ty, &counts, data, at_, depth + 1, cx), seg)?
                }
            };
            vals.push(v);
        }
        if !cx.build {
            Ok(Value::Null)
        } else if named {
            let mut m = Map::with_capacity(fields.len());
            for (f, v) in fields.iter().zip(vals) {
                m.insert(f.name.clone().unwrap_or_default(), v);
            }
            Ok(Value::Object(m))
        } else {
            Ok(Value::Array(vals))
        }
    }

    /// The lengths of a variable array of `elem` from the values of its length fields
    /// `dims`, after checking that they fit the bytes left (and, with no element, the
    /// budget of empty lists).
    #[inline(never)]
    fn var_counts(
        &self,
        elem: usize,
        dims: &[usize],
        vals: &[Value],
        data: &[u8],
        at_: usize,
        cx: &mut Ctx,
    ) -> CResult<Vec<usize>> {
        let mut counts = Vec::with_capacity(dims.len());
        let mut total: u128 = 1;
        for &d in dims {
            let c: i128 = match &vals[d] {
                Value::Number(n) => n.as_i64().map(|x| x as i128).or(n.as_u64().map(|x| x as i128)).unwrap_or(-1),
                _ => -1,
            };
            if c < 0 {
                return fail(format!("negative length {} in field {}", c, d + 1));
            }
            total = total.saturating_mul(c as u128);
            counts.push(c as u128);
        }
        self.check_room(elem, total, data, at_)?;
        if total == 0 {
            // No elements, so no bytes, but lists: (2^64-1, 0) would be 2^64 of them.
            // They are charged to the decode's budget.
            let lists = empty_lists(&counts);
            if lists > cx.lists_left {
                return fail(format!(
                    "lengths {:?} make {} empty lists, more than the {} this decode may still build (at most {} + 1 per byte of data: EMPTY_LISTS_FREE)",
                    counts, lists, cx.lists_left, EMPTY_LISTS_FREE
                ));
            }
            cx.lists_left -= lists;
        }
        // Fits in the input or the budget, so every count fits a usize.
        Ok(counts.iter().map(|c| *c as usize).collect())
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

    fn dec_array(
        &self,
        elem: usize,
        dims: &[usize],
        data: &[u8],
        at_: &mut usize,
        depth: usize,
        cx: &mut Ctx,
    ) -> CResult<Value> {
        if !cx.build {
            // row-major: an array of any dimensions is its elements one after the other
            let count = dims.iter().fold(1usize, |a, &d| a.saturating_mul(d));
            if count == 0 {
                return Ok(Value::Null); // its lists were charged to the budget already
            }
            if let Some(done) = self.check_leaves(elem, count, dims, data, at_, cx.json) {
                return done;
            }
            if count > 16 {
                if let Some(done) = self.check_columns(elem, count, dims, data, at_, cx.json) {
                    return done;
                }
            }
        }
        let mut items = Vec::with_capacity(if cx.build { dims[0] } else { 0 });
        for k in 0..dims[0] {
            let r = if dims.len() > 1 {
                self.dec_array(elem, &dims[1..], data, at_, depth + 1, cx)
            } else {
                self.dec(elem, data, at_, depth + 1, cx)
            };
            let v = at(r, || format!("[{}]", k))?;
            if cx.build {
                items.push(v);
            }
        }
        Ok(if cx.build { Value::Array(items) } else { Value::Null })
    }
}

#[cold]
#[inline(never)]
fn too_deep<T>() -> CResult<T> {
    fail(format!("the data nests deeper than {} levels", MAX_DEPTH))
}

#[cold]
#[inline(never)]
fn bad_flag<T>(x: u8, at_: usize) -> CResult<T> {
    fail(format!("pointer flag {} at offset {} is neither 0 nor 1", x, at_))
}

#[inline(never)]
fn dec_enum(labels: &[String], data: &[u8], at_: &mut usize, build: bool) -> CResult<Value> {
    let b = take(data, at_, 4, "enum")?;
    let idx = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize;
    match labels.get(idx) {
        Some(l) if build => Ok(Value::String(l.clone())),
        Some(_) => Ok(Value::Null),
        None => fail(format!(
            "enum index {} at offset {} out of range (the enum has {} labels)",
            idx,
            *at_ - 4,
            labels.len()
        )),
    }
}

impl Format {
    /// Check `count` primitive or enum elements at `at_` at once, when only checking
    /// (their room is already checked): skip numbers, look at booleans, enums and
    /// floats (which may not be NaN or infinite) in a tight loop. None for other
    /// elements; a bad element is decoded as usual, for the same error.
    fn check_leaves(
        &self,
        elem: usize,
        count: usize,
        dims: &[usize],
        data: &[u8],
        at_: &mut usize,
        json: bool,
    ) -> Option<CResult<Value>> {
        let start = *at_;
        let bad = |k: usize, at_: &mut usize| -> Option<CResult<Value>> {
            *at_ = start + k * self.min[elem];
            let mut cx = Ctx { lists_left: 0, build: false, json };
            Some(at_index(self.dec(elem, data, at_, 0, &mut cx), k, dims))
        };
        let size = self.min[elem];
        let bytes = data.get(start..start + count * size)?;
        let found = match &self.arena[elem] {
            C::Prim(Prim::Boolean) => bytes.iter().position(|b| *b > 1),
            C::Prim(Prim::Float) if json => {
                bytes.chunks_exact(4).position(|c| !f32::from_le_bytes([c[0], c[1], c[2], c[3]]).is_finite())
            }
            C::Prim(Prim::Double) if json => {
                bytes.chunks_exact(8).position(|c| !f64::from_le_bytes(c.try_into().unwrap()).is_finite())
            }
            C::Prim(Prim::String) => return None,
            C::Prim(_) => None, // integers, chars (and, not for JSON, floats): every byte pattern is valid
            C::Enum(labels) => bytes
                .chunks_exact(4)
                .position(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]) as usize >= labels.len()),
            _ => return None,
        };
        match found {
            Some(k) => bad(k, at_),
            None => {
                *at_ = start + count * size;
                Some(Ok(Value::Null))
            }
        }
    }
}

impl Format {
    /// The columns of arena node `i` if it is fixed-size with at most COLUMN_ITEMS items.
    fn columns_of(&self, i: usize) -> Option<&[Col]> {
        self.columns[i]
            .get_or_init(|| {
                let mut cols = Vec::new();
                let mut items = 0;
                self.layout(i, 0, &mut cols, &mut items).map(|_| cols)
            })
            .as_deref()
    }

    /// Append the columns of node `i` at byte `off`; its size, or None if it is not
    /// fixed-size or too large.
    fn layout(&self, i: usize, off: usize, cols: &mut Vec<Col>, items: &mut usize) -> Option<usize> {
        *items += 1;
        if *items > COLUMN_ITEMS {
            return None;
        }
        match &self.arena[i] {
            C::Prim(Prim::String) | C::Pointer(_) | C::Placeholder => None,
            C::Prim(p) => {
                match p {
                    Prim::Boolean => cols.push(Col::Bool(off)),
                    Prim::Float => cols.push(Col::F32(off)),
                    Prim::Double => cols.push(Col::F64(off)),
                    _ => {}
                }
                Some(p.size())
            }
            C::Enum(labels) => {
                cols.push(Col::Enum(off, labels.len()));
                Some(4)
            }
            C::Fixed { elem, dims } => {
                let n: usize = dims.iter().product();
                let mut size = 0;
                for _ in 0..n {
                    size += self.layout(*elem, off + size, cols, items)?;
                }
                Some(size)
            }
            C::Struct { fields, .. } => {
                let mut size = 0;
                for f in fields {
                    if f.var_dims.is_some() {
                        return None;
                    }
                    size += self.layout(f.ty, off + size, cols, items)?;
                }
                Some(size)
            }
        }
    }

    /// Check `count` small fixed-size elements at `at_` column by column, when only
    /// checking (their room is already checked). None for other elements; the first
    /// bad element is decoded as usual, for the same error.
    fn check_columns(
        &self,
        elem: usize,
        count: usize,
        dims: &[usize],
        data: &[u8],
        at_: &mut usize,
        json: bool,
    ) -> Option<CResult<Value>> {
        let cols = self.columns_of(elem)?;
        let size = self.min[elem];
        let start = *at_;
        let bytes = data.get(start..start + count * size)?;
        let first_bad = |ok: &dyn Fn(&[u8]) -> bool, off: usize, width: usize| -> Option<usize> {
            (0..count).find(|k| !ok(&bytes[k * size + off..k * size + off + width]))
        };
        let mut first: Option<usize> = None;
        for col in cols {
            let found = match *col {
                Col::Bool(o) => first_bad(&|b| b[0] <= 1, o, 1),
                Col::F32(_) | Col::F64(_) if !json => None,
                Col::F32(o) => first_bad(&|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite(), o, 4),
                Col::F64(o) => first_bad(&|b| f64::from_le_bytes(b.try_into().unwrap()).is_finite(), o, 8),
                Col::Enum(o, n) => first_bad(&|b| (u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize) < n, o, 4),
            };
            if let Some(k) = found {
                first = Some(first.map_or(k, |f| f.min(k)));
            }
        }
        match first {
            Some(k) => {
                *at_ = start + k * size;
                let mut cx = Ctx { lists_left: 0, build: false, json };
                Some(at_index(self.dec(elem, data, at_, 0, &mut cx), k, dims))
            }
            None => {
                *at_ = start + count * size;
                Some(Ok(Value::Null))
            }
        }
    }
}

/// `r` with the path of element `k` (row-major) of an array of shape `dims`: `[i][j]`.
fn at_index<T>(r: CResult<T>, k: usize, dims: &[usize]) -> CResult<T> {
    r.map_err(|mut f| {
        let mut k = k;
        for &d in dims.iter().rev() {
            f.path.push(format!("[{}]", k % d.max(1)));
            k /= d.max(1);
        }
        f
    })
}

/// The state of one decode (or check).
struct Ctx {
    /// How many more lists without elements it may build (EMPTY_LISTS_FREE + 1 per byte).
    lists_left: u128,
    /// False when only checking: no values are built.
    build: bool,
    /// True when the values are JSON ones, so a float must be finite (NaN and the
    /// infinities are valid on the wire, but a `serde_json::Value` cannot hold them).
    json: bool,
}

/// The lists a variable array of shape `counts` with no element builds: itself, and the
/// rows up to the first zero length. (5, 0) -> 6, (0, 5) -> 1, (2, 3, 0) -> 9.
fn empty_lists(counts: &[u128]) -> u128 {
    let (mut lists, mut level) = (1u128, 1u128);
    for c in &counts[..counts.len() - 1] {
        level = level.saturating_mul(*c);
        if level == 0 {
            break;
        }
        lists = lists.saturating_add(level);
    }
    lists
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

fn dec_prim(p: Prim, data: &[u8], at_: &mut usize, build: bool, json: bool) -> CResult<Value> {
    let start = *at_;
    let b = take(data, at_, p.size(), p.name())?;
    Ok(match p {
        Prim::Float | Prim::Double if !build && !json => Value::Null,
        Prim::Char if !build => Value::Null,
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
                Ok(_) if !build => Value::Null,
                Ok(s) => Value::String(s.to_string()),
                Err(e) => return fail(format!("string at offset {} is not valid UTF-8: {}", start, e)),
            }
        }
    })
}

// ------------------------------------------------------------------------- typed arrays

/// A number type of the format language, as a Rust type: the little-endian bytes of a
/// slice of it are an array of that primitive on the wire (no padding, row-major).
pub trait LeNum: Copy {
    /// The format primitive (`Prim::Float` for `f32`, ...).
    const PRIM: Prim;
    /// Its size in bytes.
    const SIZE: usize;
    /// The value of `SIZE` little-endian bytes.
    fn from_le(b: &[u8]) -> Self;
    /// Append its little-endian bytes.
    fn put_le(self, out: &mut Vec<u8>);
    /// Write its little-endian bytes to `dst` (`SIZE` bytes long).
    fn write_to(self, dst: &mut [u8]);
}

macro_rules! le_num {
    ($($t:ty => $p:ident),*) => {$(
        impl LeNum for $t {
            const PRIM: Prim = Prim::$p;
            const SIZE: usize = std::mem::size_of::<$t>();
            #[inline]
            fn from_le(b: &[u8]) -> Self {
                <$t>::from_le_bytes(b.try_into().unwrap())
            }
            #[inline]
            fn put_le(self, out: &mut Vec<u8>) {
                out.extend_from_slice(&self.to_le_bytes());
            }
            #[inline]
            fn write_to(self, dst: &mut [u8]) {
                dst.copy_from_slice(&self.to_le_bytes());
            }
        }
    )*};
}
le_num!(i8 => Byte, u8 => UByte, i16 => Short, u16 => UShort, i32 => Int, u32 => UInt,
        i64 => Long, u64 => ULong, f32 => Float, f64 => Double);

/// Append the wire bytes of `xs` (an array of `T::PRIM`, row-major) to `out`.
pub fn write_le<T: LeNum>(xs: &[T], out: &mut Vec<u8>) {
    let start = out.len();
    out.resize(start + xs.len() * T::SIZE, 0);
    for (dst, &x) in out[start..].chunks_exact_mut(T::SIZE).zip(xs) {
        x.write_to(dst);
    }
}

/// The numbers whose wire bytes are `bytes` (its length a multiple of `T::SIZE`; a
/// remainder is ignored). A copy: the bytes of a message are not aligned for `T`.
pub fn read_le<T: LeNum>(bytes: &[u8]) -> Vec<T> {
    bytes.chunks_exact(T::SIZE).map(T::from_le).collect()
}

/// The elements of an array of numbers, row-major, in their Rust type.
#[derive(Debug, Clone, PartialEq)]
pub enum Nums {
    I8(Vec<i8>),
    U8(Vec<u8>),
    I16(Vec<i16>),
    U16(Vec<u16>),
    I32(Vec<i32>),
    U32(Vec<u32>),
    I64(Vec<i64>),
    U64(Vec<u64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

macro_rules! nums_dispatch {
    ($self:expr, $v:ident => $e:expr) => {
        match $self {
            Nums::I8($v) => $e,
            Nums::U8($v) => $e,
            Nums::I16($v) => $e,
            Nums::U16($v) => $e,
            Nums::I32($v) => $e,
            Nums::U32($v) => $e,
            Nums::I64($v) => $e,
            Nums::U64($v) => $e,
            Nums::F32($v) => $e,
            Nums::F64($v) => $e,
        }
    };
}

macro_rules! nums_from {
    ($($t:ty => $var:ident, $get:ident),*) => {
        $(impl From<Vec<$t>> for Nums {
            fn from(v: Vec<$t>) -> Self {
                Nums::$var(v)
            }
        })*
        impl Nums {
            $(
            /// The elements if they are of this type.
            pub fn $get(&self) -> Option<&[$t]> {
                match self {
                    Nums::$var(v) => Some(v),
                    _ => None,
                }
            }
            )*
        }
    };
}
nums_from!(i8 => I8, as_i8, u8 => U8, as_u8, i16 => I16, as_i16, u16 => U16, as_u16, i32 => I32, as_i32,
           u32 => U32, as_u32, i64 => I64, as_i64, u64 => U64, as_u64, f32 => F32, as_f32, f64 => F64, as_f64);

impl Nums {
    /// The number of elements.
    pub fn len(&self) -> usize {
        nums_dispatch!(self, v => v.len())
    }

    /// True when there are none.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The format primitive of the elements.
    pub fn prim(&self) -> Prim {
        match self {
            Nums::I8(_) => Prim::Byte,
            Nums::U8(_) => Prim::UByte,
            Nums::I16(_) => Prim::Short,
            Nums::U16(_) => Prim::UShort,
            Nums::I32(_) => Prim::Int,
            Nums::U32(_) => Prim::UInt,
            Nums::I64(_) => Prim::Long,
            Nums::U64(_) => Prim::ULong,
            Nums::F32(_) => Prim::Float,
            Nums::F64(_) => Prim::Double,
        }
    }

    /// Append the wire bytes of the elements.
    pub fn write_le(&self, out: &mut Vec<u8>) {
        nums_dispatch!(self, v => write_le(v, out))
    }

    /// The elements of primitive `p` (a number type) whose wire bytes are `bytes`.
    pub fn read_le(p: Prim, bytes: &[u8]) -> Option<Nums> {
        Some(match p {
            Prim::Byte => Nums::I8(read_le(bytes)),
            Prim::UByte => Nums::U8(bytes.to_vec()),
            Prim::Short => Nums::I16(read_le(bytes)),
            Prim::UShort => Nums::U16(read_le(bytes)),
            Prim::Int => Nums::I32(read_le(bytes)),
            Prim::UInt => Nums::U32(read_le(bytes)),
            Prim::Long => Nums::I64(read_le(bytes)),
            Prim::ULong => Nums::U64(read_le(bytes)),
            Prim::Float => Nums::F32(read_le(bytes)),
            Prim::Double => Nums::F64(read_le(bytes)),
            _ => return None,
        })
    }
}

/// An array of numbers of shape `dims` (a fixed array's dimensions, or a variable
/// array's lengths), its elements row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NumArray {
    pub dims: Vec<usize>,
    pub nums: Nums,
}

impl NumArray {
    /// An array of shape `dims` of `nums` (`Vec<f32>`, `Vec<u8>`, ...).
    pub fn new(dims: impl Into<Vec<usize>>, nums: impl Into<Nums>) -> Self {
        NumArray { dims: dims.into(), nums: nums.into() }
    }
}

/// A value whose arrays of numbers are typed ([`Format::decode_typed`],
/// [`Format::encode_typed`]): a struct is its fields in format order, an array of a
/// number primitive (fixed or variable, any dimensions) directly in a struct or at the
/// top is a [`NumArray`], and everything else (scalars, strings, pointers, arrays of
/// other elements, and what is inside them) a JSON [`Value`] as in [`Format::decode`].
#[derive(Debug, Clone, PartialEq)]
pub enum Typed {
    Value(Value),
    Array(NumArray),
    /// The fields in format order, with their names (None in a positional struct).
    Struct(Vec<(Option<String>, Typed)>),
}

impl Typed {
    /// The field `name` of a named struct.
    pub fn get(&self, name: &str) -> Option<&Typed> {
        match self {
            Typed::Struct(fields) => fields.iter().find(|(n, _)| n.as_deref() == Some(name)).map(|(_, t)| t),
            _ => None,
        }
    }

    /// The array, if this is one.
    pub fn array(&self) -> Option<&NumArray> {
        match self {
            Typed::Array(a) => Some(a),
            _ => None,
        }
    }

    /// The JSON value, if this is one.
    pub fn value(&self) -> Option<&Value> {
        match self {
            Typed::Value(v) => Some(v),
            _ => None,
        }
    }
}

impl From<Value> for Typed {
    fn from(v: Value) -> Self {
        Typed::Value(v)
    }
}

impl From<NumArray> for Typed {
    fn from(a: NumArray) -> Self {
        Typed::Array(a)
    }
}

impl Format {
    /// Like [`decode`](Self::decode), with its arrays of numbers as [`NumArray`]s (see
    /// [`Typed`]): each is one copy of its bytes (`from_le_bytes`), no JSON value per
    /// element; NaN and infinite floats in them are fine (in a [`Typed::Value`] they
    /// are an error, as for `decode`). So it accepts what `decode` accepts, and more.
    pub fn decode_typed(&self, data: &[u8]) -> Result<Typed, DataError> {
        match self.root {
            None => self.decode(data).map(Typed::Value),
            Some(r) => {
                let mut at = 0usize;
                let mut cx = Ctx { lists_left: EMPTY_LISTS_FREE as u128 + data.len() as u128, build: true, json: true };
                let t = self.dec_t(r, data, &mut at, 0, &mut cx).map_err(|f| self.finish_error(f))?;
                self.trailing(data, at)?;
                Ok(t)
            }
        }
    }

    /// The bytes of `value` (see [`Typed`]): a [`NumArray`] must have the element type
    /// and the shape of its array (for a variable array, the values of its length
    /// fields); its elements are written whole. A [`Typed::Value`] anywhere is encoded
    /// as by [`encode`](Self::encode), so a plain JSON value works too.
    pub fn encode_typed(&self, value: &Typed) -> Result<Vec<u8>, DataError> {
        let mut out = Vec::new();
        match (self.root, value) {
            (None, Typed::Value(v)) => self.encode_into(v, &mut out)?,
            (None, _) => return Err(DataError("the empty format takes no data (null)".into())),
            (Some(r), _) => self.enc_t(r, value, &mut out).map_err(|f| self.finish_error(f))?,
        }
        Ok(out)
    }

    /// The number primitive of arena node `i`, if it is one.
    fn num_prim(&self, i: usize) -> Option<Prim> {
        match &self.arena[i] {
            C::Prim(p) if !matches!(p, Prim::Boolean | Prim::Char | Prim::String) => Some(*p),
            _ => None,
        }
    }

    /// The `counts` numbers `p` at `at_` (their room is already checked).
    fn take_nums(&self, p: Prim, counts: &[usize], data: &[u8], at_: &mut usize) -> Typed {
        let n = counts.iter().fold(1usize, |a, &d| a.saturating_mul(d));
        let bytes = &data[*at_..*at_ + n * p.size()];
        *at_ += n * p.size();
        Typed::Array(NumArray { dims: counts.to_vec(), nums: Nums::read_le(p, bytes).expect("a number primitive") })
    }

    fn dec_t(&self, i: usize, data: &[u8], at_: &mut usize, depth: usize, cx: &mut Ctx) -> CResult<Typed> {
        match &self.arena[i] {
            C::Fixed { elem, dims } => match self.num_prim(*elem) {
                Some(p) => {
                    self.check_room(*elem, dims.iter().product::<usize>() as u128, data, *at_)?;
                    Ok(self.take_nums(p, dims, data, at_))
                }
                None => self.dec(i, data, at_, depth, cx).map(Typed::Value),
            },
            C::Struct { fields, .. } => {
                let mut lengths: Vec<Value> = Vec::with_capacity(fields.len());
                let mut out = Vec::with_capacity(fields.len());
                for (k, f) in fields.iter().enumerate() {
                    let seg = || match &f.name {
                        Some(n) => format!(".{}", n),
                        None => format!("[{}]", k),
                    };
                    let t = match &f.var_dims {
                        None => at(self.dec_t(f.ty, data, at_, depth + 1, cx), seg)?,
                        Some(dims) => {
                            let counts = at(self.var_counts(f.ty, dims, &lengths, data, *at_, cx), seg)?;
                            match self.num_prim(f.ty) {
                                Some(p) => self.take_nums(p, &counts, data, at_),
                                None => Typed::Value(at(self.dec_array(f.ty, &counts, data, at_, depth + 1, cx), seg)?),
                            }
                        }
                    };
                    lengths.push(match &t {
                        Typed::Value(v @ Value::Number(_)) => v.clone(),
                        _ => Value::Null,
                    });
                    out.push((f.name.clone(), t));
                }
                Ok(Typed::Struct(out))
            }
            _ => self.dec(i, data, at_, depth, cx).map(Typed::Value),
        }
    }

    fn enc_t(&self, i: usize, t: &Typed, out: &mut Vec<u8>) -> CResult<()> {
        match t {
            Typed::Value(v) => self.enc(i, v, out, 0),
            Typed::Array(a) => match &self.arena[i] {
                C::Fixed { elem, dims } => self.enc_nums(*elem, dims, a, out),
                _ => fail("a NumArray is given where the format has no array of numbers"),
            },
            Typed::Struct(items) => {
                let fields = match &self.arena[i] {
                    C::Struct { fields, .. } => fields,
                    _ => return fail("a Typed::Struct is given where the format has no struct"),
                };
                if items.len() != fields.len() {
                    return fail(format!("expected {} field value(s), got {}", fields.len(), items.len()));
                }
                for (k, (f, (name, item))) in fields.iter().zip(items).enumerate() {
                    let seg = || match &f.name {
                        Some(n) => format!(".{}", n),
                        None => format!("[{}]", k),
                    };
                    if name.is_some() && name != &f.name {
                        return at(fail(format!("field {} is given as {:?}", k + 1, name.as_deref().unwrap_or(""))), seg);
                    }
                    match &f.var_dims {
                        None => at(self.enc_t(f.ty, item, out), seg)?,
                        Some(dims) => {
                            let mut counts = Vec::with_capacity(dims.len());
                            for &d in dims {
                                match items[d].1.value().and_then(int_of) {
                                    Some(c) if c >= 0 && c <= usize::MAX as i128 => counts.push(c as usize),
                                    _ => return at(fail(format!("length field {} is not a count", d + 1)), seg),
                                }
                            }
                            let r = match item {
                                Typed::Array(a) => self.enc_nums(f.ty, &counts, a, out),
                                Typed::Value(v) => self.enc_var(f.ty, &counts, v, out, 1),
                                Typed::Struct(_) => fail("expected an array, got a Typed::Struct"),
                            };
                            at(r, seg)?
                        }
                    }
                }
                Ok(())
            }
        }
    }

    fn enc_nums(&self, elem: usize, dims: &[usize], a: &NumArray, out: &mut Vec<u8>) -> CResult<()> {
        let p = match self.num_prim(elem) {
            Some(p) => p,
            None => return fail("a NumArray is given for an array whose elements are not numbers"),
        };
        if a.nums.prim() != p {
            return fail(format!("expected an array of {}, got one of {}", p.name(), a.nums.prim().name()));
        }
        if a.dims != dims {
            return fail(format!("expected an array of shape {:?}, got shape {:?}", dims, a.dims));
        }
        let n = dims.iter().fold(1usize, |x, &d| x.saturating_mul(d));
        if a.nums.len() != n {
            return fail(format!("an array of shape {:?} has {} elements, got {}", dims, n, a.nums.len()));
        }
        a.nums.write_le(out);
        Ok(())
    }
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
        // MAX_DEPTH levels take about 1 MiB of stack in a release build, but 2-4 MiB in a
        // debug one: more than a test thread has.
        std::thread::Builder::new()
            .stack_size(16 << 20)
            .spawn(|| {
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
                assert_eq!(f.check(&b).unwrap_err(), e);
            })
            .unwrap()
            .join()
            .unwrap();
    }

    // ---------------------------------------------------------------- limits (issue #14)

    use std::time::{Duration, Instant};

    /// Generous: the machine is shared and this may be a debug build.
    const QUICK: Duration = Duration::from_secs(2);

    /// `text` is refused at `position` with a message naming `limit`, quickly.
    fn refused(reg: &mut Registry, text: &str, position: usize, limit: &str) -> FormatError {
        let t = Instant::now();
        let e = reg.compile(text).expect_err("over a limit: refused");
        assert!(t.elapsed() < QUICK, "{limit}: refusing took {:?}", t.elapsed());
        assert_eq!(e.position, Some(position), "{limit}: {e}");
        assert!(e.message.contains(limit), "{e}");
        assert!(e.to_string().len() < 2 * text.len().min(MAX_TEXT_LENGTH) + 500, "a short message");
        e
    }

    fn repeat(item: &str, n: usize, sep: &str) -> String {
        vec![item; n].join(sep)
    }

    #[test]
    fn the_attacks_of_issue_14_are_refused_quickly() {
        let mut r = Registry::new();
        // 14 bytes that asked for 1.6 GiB
        let e = refused(&mut r, "[int:20000000]", 5, "MAX_ARRAY_ELEMENTS");
        assert!(e.message.contains("20000000") && e.message.contains("16777216"), "{e}");
        refused(&mut r, "[int:2147483647]", 5, "MAX_ARRAY_ELEMENTS");
        refused(&mut r, &format!("[int:{}]", "9".repeat(5000)), 5, "MAX_ARRAY_ELEMENTS");
        refused(&mut r, "[int:4096,4097]", 10, "MAX_ARRAY_ELEMENTS");
        // a 20k-field struct is longer than MAX_TEXT_LENGTH; 13k fields are not
        let text = format!("{{{}}}", repeat("int", 20_000, ", "));
        refused(&mut r, &text, MAX_TEXT_LENGTH, "MAX_TEXT_LENGTH");
        let text = format!("{{{}}}", repeat("int", 13_000, ", "));
        refused(&mut r, &text, 1 + 5 * MAX_FIELDS, "MAX_FIELDS");
        // a long text, even of spaces, and one that is long only in bytes
        let text = format!("int{}", " ".repeat(10 << 20));
        let e = refused(&mut r, &text, MAX_TEXT_LENGTH, "MAX_TEXT_LENGTH");
        assert!(e.to_string().len() < 400, "{e}");
        let ok = format!("{}{}", "int", " ".repeat(MAX_TEXT_LENGTH - 3));
        r.compile(&ok).unwrap();
        let e = r.compile(&format!("int {}", "é".repeat(30_000))).unwrap_err(); // 60 kB, 30k characters
        assert_eq!(e.position, Some(4), "a bad character, not too long: {e}");
    }

    #[test]
    fn every_limit_is_refused_at_its_position() {
        let mut r = Registry::new();
        r.define("Point", "{x: double, y: double}").unwrap();
        let n = MAX_NESTING;
        refused(&mut r, &format!("{}int{}", "{".repeat(n + 1), "}".repeat(n + 1)), n, "MAX_NESTING");
        refused(&mut r, &format!("{}int{}", "[".repeat(n + 1), ":1]".repeat(n + 1)), n, "MAX_NESTING");
        refused(&mut r, &format!("{}*int{}", "*{int, ".repeat(n / 2), "}".repeat(n / 2)), 7 * (n / 2), "MAX_NESTING");
        refused(&mut r, &format!("{}Point{}", "{x: ".repeat(n), "}".repeat(n)), 4 * n, "MAX_NESTING");
        // through names: Point is a name and a struct, 2 levels
        let e = refused(&mut r, &format!("{}Point{}", "{x: ".repeat(n - 1), "}".repeat(n - 1)), 4 * (n - 1), "MAX_NESTING");
        assert!(e.message.contains("through format"), "{e}");
        r.compile(&format!("{}Point{}", "{x: ".repeat(n - 2), "}".repeat(n - 2))).unwrap();
        let labels: Vec<String> = (0..=MAX_LABELS).map(|i| format!("L{i}")).collect();
        let text = format!("{{enum {}}}", labels.join(", "));
        let at = text.rfind("L4096").unwrap();
        refused(&mut r, &text, at, "MAX_LABELS");
        refused(&mut r, &format!("[int:{}]", repeat("1", MAX_DIMENSIONS + 1, ",")), 5 + 2 * MAX_DIMENSIONS, "MAX_DIMENSIONS");
        refused(&mut r, &format!("{{int, <int:{}>}}", repeat("1", MAX_DIMENSIONS + 1, ",")), 11 + 2 * MAX_DIMENSIONS, "MAX_DIMENSIONS");
        refused(&mut r, "[double:2097153]", 0, "MAX_MIN_SIZE");
        refused(&mut r, "{int, [double:2097152]}", 0, "MAX_MIN_SIZE");
        refused(&mut r, "*{int, [double:2097153]}", 7, "MAX_MIN_SIZE");
        refused(&mut r, "{int, <[[int:4096]:4097]:1>}", 7, "MAX_MIN_SIZE");
        r.compile("{int, *[double:2097152]}").unwrap();
    }

    #[test]
    fn names_cannot_multiply_work() {
        // A0 = double, A<k> = {a: A<k-1>, b: A<k-1>}: 2^(k+2) nodes. Defined from the top
        // down, nothing is known when each is defined; compiling A60 meets them all.
        let mut r = Registry::new();
        for k in (1..=60).rev() {
            r.define(&format!("A{k}"), &format!("{{a: A{}, b: A{}}}", k - 1, k - 1)).unwrap();
        }
        r.define("A0", "double").unwrap();
        let t = Instant::now();
        let e = r.compile("A60").unwrap_err();
        assert!(t.elapsed() < QUICK, "{:?}", t.elapsed());
        assert!(e.message.contains("MAX_NESTING"), "{e}"); // 121 levels deep: that comes first
        let t = Instant::now();
        let e = r.compile("A15").unwrap_err(); // 31 levels, 2^17 - 2 nodes
        assert!(t.elapsed() < QUICK, "{:?}", t.elapsed());
        assert!(e.message.contains("MAX_NODES") && e.message.contains("65537"), "{e}");
        assert_eq!(e.position, Some(0));
        let f = r.compile("A14").unwrap(); // 65534 nodes: the largest accepted
        assert_eq!(f.min[f.root.unwrap()], 8 << 14);
        let e = r.compile("{A14, A14}").unwrap_err();
        assert_eq!(e.position, Some(6), "{e}");
        // once defined bottom up, a definition over a limit is refused when it is defined
        let mut r = Registry::new();
        r.define("A0", "double").unwrap();
        for k in 1..=14 {
            r.define(&format!("A{k}"), &format!("{{a: A{}, b: A{}}}", k - 1, k - 1)).unwrap();
        }
        let e = r.define("A15", "{a: A14, b: A14}").unwrap_err();
        assert_eq!(e.position, Some(12), "{e}");
        assert!(e.message.contains("in format \"A15\"") && e.message.contains("MAX_NODES"), "{e}");
        assert!(!r.contains("A15"));
        // a long chain of names is deep, not a long recursion
        let mut r = Registry::new();
        for k in 0..100_000 {
            r.define(&format!("C{k}"), &format!("C{}", k + 1)).unwrap();
        }
        r.define("C100000", "int").unwrap();
        let t = Instant::now();
        assert!(r.compile("C0").unwrap_err().message.contains("MAX_NESTING"));
        assert!(t.elapsed() < QUICK);
        // recursion through pointers still works, and counts once
        r.define("Tree", "{value: int, left: *Tree, right: *Tree}").unwrap();
        r.compile("{a: Tree, b: Tree}").unwrap();
    }

    #[test]
    fn the_largest_accepted_formats_work() {
        let t = Instant::now();
        let f = compile("[double:1000000]").unwrap(); // 8 MB: fine
        let g = compile("[ubyte:16777216]").unwrap(); // 16 MiB: the largest fixed array
        let h = compile(&format!("{{{}}}", repeat("[double:2048]", MAX_FIELDS, ", "))).unwrap(); // 16 MiB
        let labels: Vec<String> = (0..MAX_LABELS).map(|i| format!("L{i}")).collect();
        let e = compile(&format!("{{enum {}}}", labels.join(", "))).unwrap();
        let d = compile(&format!("{}int{}", "{".repeat(MAX_NESTING), "}".repeat(MAX_NESTING))).unwrap();
        let m = compile(&format!("[ubyte:{}]", repeat("1", MAX_DIMENSIONS, ","))).unwrap();
        assert!(t.elapsed() < QUICK, "compiling took {:?}", t.elapsed());
        assert_eq!(e.decode(&4095u32.to_le_bytes()).unwrap(), json!("L4095"));
        assert_eq!(d.decode(&7i32.to_le_bytes()).unwrap().to_string(), format!("{}7{}", "[".repeat(32), "]".repeat(32)));
        assert_eq!(m.decode(&[9]).unwrap().to_string(), format!("{}9{}", "[".repeat(16), "]".repeat(16)));
        let v = json!((0..1_000_000).map(|i| i as f64).collect::<Vec<_>>());
        let b = f.encode(&v).unwrap();
        assert_eq!(b.len(), 8_000_000);
        assert_eq!(f.decode(&b).unwrap(), v);
        let t = Instant::now();
        g.check(&vec![0u8; 16 << 20]).unwrap();
        h.check(&vec![0u8; 16 << 20]).unwrap();
        assert!(t.elapsed() < QUICK * 5, "checking 32 MiB took {:?}", t.elapsed());
        assert!(g.check(&vec![0u8; (16 << 20) - 1]).is_err());
    }

    #[test]
    fn lists_without_elements_are_budgeted() {
        let f = compile("{uint, uint, <int:1,2>}").unwrap();
        let b = |rows: u32, cols: u32| [rows.to_le_bytes(), cols.to_le_bytes()].concat();
        assert_eq!(f.decode(&b(3, 0)).unwrap(), json!([3, 0, [[], [], []]]));
        let ok = EMPTY_LISTS_FREE as u32 - 1 + 8; // 1 + rows lists <= 65536 + 8 bytes
        assert_eq!(f.decode(&b(ok, 0)).unwrap()[2].as_array().unwrap().len(), ok as usize);
        f.check(&b(ok, 0)).unwrap();
        let e = f.decode(&b(ok + 1, 0)).unwrap_err();
        assert!(e.0.contains("empty lists") && e.0.contains("EMPTY_LISTS_FREE"), "{e}");
        assert_eq!(f.check(&b(ok + 1, 0)).unwrap_err(), e);
        // the budget is the decode's, not the array's
        let g = compile("{uint, uint, <int:1,2>, <int:1,2>}").unwrap();
        assert!(g.decode(&b(40_000, 0)).is_err());
        assert!(g.check(&b(40_000, 0)).is_err());
        g.decode(&b(30_000, 0)).unwrap();
        // many empty arrays, one byte each: refused once past the budget
        let h = compile(&format!("{{uint, <{{ubyte, {}}}:1>}}", repeat("<int:1>", 100, ", "))).unwrap();
        let mut data = 700u32.to_le_bytes().to_vec();
        data.extend(vec![0u8; 700]); // 70,000 empty lists from 704 bytes
        assert!(h.decode(&data).unwrap_err().0.contains("empty lists"));
        let mut data = 600u32.to_le_bytes().to_vec();
        data.extend(vec![0u8; 600]); // 60,000
        h.decode(&data).unwrap();
        h.check(&data).unwrap();
    }

    #[test]
    fn check_and_decode_agree_on_big_arrays() {
        // the checks at once (leaves, columns) against decode, element by element
        let mut seed: u64 = 14;
        let mut rnd = move |n: usize| -> usize {
            seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((seed >> 33) as usize) % n.max(1)
        };
        let texts = [
            "[boolean:300]",
            "[{enum A, B, C}:300]",
            "[float:300]",
            "[double:2,150]",
            "[{int, boolean}:300]",
            "[{boolean, [boolean:3], {enum X, Y}, double}:300]",
            "{uint, <boolean:1>}",
            "{uint, <{enum A, B}:1>}",
            "{uint, <{boolean, int}:1>}",
            "{uint, uint, <{boolean, float}:1,2>}",
            "{uint, <[{boolean, ubyte}:3]:1>}",
            "{ubyte, [{boolean, *int}:40]}",
            "[boolean:3,100]",
            "[{enum A, B}:4,5,6]",
            "{uint, uint, <boolean:1,2>}",
            "{uint, uint, <{enum A, B, C}:1,2>}",
        ];
        for text in texts {
            let f = compile(text).unwrap();
            for _ in 0..60 {
                // a body of zeros (valid) with a few bytes set to 1, 2, 0x80 or 0xff
                let mut data = match text {
                    t if t.starts_with("{uint, uint,") => [7u32.to_le_bytes(), 30u32.to_le_bytes()].concat(),
                    t if t.starts_with("{uint,") => (rnd(400) as u32).to_le_bytes().to_vec(),
                    t if t.starts_with("{ubyte,") => vec![1],
                    _ => vec![],
                };
                let room = f.min[f.root.unwrap()].max(1) * 2 + 3000;
                data.extend(vec![0u8; room]);
                for _ in 0..rnd(4) {
                    let i = rnd(data.len());
                    data[i] = [1, 2, 0x80, 0xff][rnd(4)];
                }
                for len in [data.len(), rnd(data.len())] {
                    let d = &data[..len];
                    assert_eq!(f.check(d), f.decode(d).map(|_| ()), "{text}");
                    // validate accepts all that decode_typed does (and NaNs anywhere)
                    match f.validate(d) {
                        Ok(()) => assert!(f.decode(d).is_ok() || f.check(d).is_err(), "{text}"),
                        Err(e) => assert_eq!(Err(e), f.decode_typed(d).map(|_| ()), "{text}"),
                    }
                }
            }
        }
    }

    /// `cargo test --release --lib format::tests::timings -- --ignored --nocapture`
    #[test]
    #[ignore]
    fn timings() {
        fn time<T>(what: &str, f: impl FnOnce() -> T) -> T {
            let t = Instant::now();
            let r = f();
            eprintln!("{what}: {:.3} ms", t.elapsed().as_secs_f64() * 1000.0);
            r
        }
        let labels: Vec<String> = (0..MAX_LABELS).map(|i| format!("L{i}")).collect();
        for text in [
            "[int:20000000]".to_string(),
            format!("{{{}}}", repeat("int", 13_000, ", ")),
            format!("int{}", " ".repeat(MAX_TEXT_LENGTH - 3)),
            format!("{{{}}}", repeat("ubyte", MAX_FIELDS, ", ")),
            format!("{{enum {}}}", labels.join(", ")),
            format!("{{{}}}", repeat("[double:2048]", MAX_FIELDS, ", ")),
            "[ubyte:16777216]".to_string(),
        ] {
            let r = time(&format!("compile {}", abbrev(&text)), || compile(&text));
            eprintln!("    {}", r.map(|_| "ok".to_string()).unwrap_or_else(|e| e.message));
        }
        let mut r = Registry::new();
        for k in (1..=60).rev() {
            r.define(&format!("A{k}"), &format!("{{a: A{}, b: A{}}}", k - 1, k - 1)).unwrap();
        }
        r.define("A0", "double").unwrap();
        time("compile A14 (65534 nodes, first time)", || r.compile("A14").unwrap());
        time("compile {A14, A14} (refused)", || r.compile("{A14, A14}").unwrap_err());
        let g = compile("[ubyte:16777216]").unwrap();
        let zeros = vec![0u8; 16 << 20];
        time("check 16 MiB [ubyte:16777216]", || g.check(&zeros).unwrap());
        time("decode 16 MiB [ubyte:16777216]", || g.decode(&zeros).unwrap());
        let h = compile("{uint, <{boolean, int}:1>}").unwrap();
        let n = ((16u32 << 20) - 4) / 5;
        let mut body = n.to_le_bytes().to_vec();
        body.extend(vec![0u8; 5 * n as usize]);
        time("check 16 MiB {uint, <{boolean, int}:1>}", || h.check(&body).unwrap());
        time("decode 16 MiB {uint, <{boolean, int}:1>}", || h.decode(&body).unwrap());
    }

    #[test]
    fn check_agrees_with_decode_on_the_vectors() {
        let dir = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
        let text = std::fs::read_to_string(std::path::Path::new(&dir).join("../vectors/vectors.json")).unwrap();
        let doc: Value = serde_json::from_str(&text).unwrap();
        let mut reg = Registry::new();
        for (name, t) in doc["formats"].as_object().unwrap() {
            reg.define(name, t.as_str().unwrap()).unwrap();
        }
        let unhex = |s: &str| -> Vec<u8> {
            (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
        };
        for v in doc["valid"].as_array().unwrap() {
            let f = reg.compile(v["format"].as_str().unwrap()).unwrap();
            f.check(&unhex(v["hex"].as_str().unwrap())).unwrap_or_else(|e| panic!("{}: {e}", v["name"]));
        }
        for v in doc["invalid_bytes"].as_array().unwrap() {
            let f = reg.compile(v["format"].as_str().unwrap()).unwrap();
            let data = unhex(v["hex"].as_str().unwrap());
            assert_eq!(f.check(&data).unwrap_err(), f.decode(&data).unwrap_err());
        }
    }
}
