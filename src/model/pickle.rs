//! A restricted unpickler for checkpoints written by `torch.save`.
//!
//! A checkpoint is untrusted input: a pickle can name any Python callable. This reader knows the
//! opcodes `torch.save` emits for tensors and plain containers (dicts, lists, tuples, numbers,
//! strings) and the handful of globals that rebuild tensors; any other global is refused, and
//! nothing is ever executed. Tensor data stays in the archive: a tensor here is a reference to
//! its storage (`data/<key>`), read later only if the forward pass needs it.

use std::collections::HashMap;

/// A value of the pickled object graph.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion-ordered key/value pairs (dict and OrderedDict).
    Dict(Vec<(Value, Value)>),
    /// An allowed global, by module and name.
    Global(String, String),
    /// A storage reference from a persistent id.
    Storage {
        dtype: String,
        key: String,
    },
    /// A tensor view of a storage.
    Tensor(TensorRef),
}

/// Where a tensor's elements are: a storage file in the archive, an element offset, a shape and strides.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    pub dtype: String,
    pub key: String,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

impl Value {
    /// The value under a string key of a dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items.iter().find(|(k, _)| matches!(k, Value::Str(s) if s == key)).map(|(_, v)| v),
            _ => None,
        }
    }
}

const ALLOWED_GLOBALS: &[(&str, &str)] = &[
    ("collections", "OrderedDict"),
    ("torch._utils", "_rebuild_tensor_v2"),
    ("torch._utils", "_rebuild_parameter"),
    ("torch", "FloatStorage"),
    ("torch", "HalfStorage"),
    ("torch", "BFloat16Storage"),
    ("torch", "DoubleStorage"),
    ("torch", "LongStorage"),
    ("torch", "IntStorage"),
    ("torch", "ShortStorage"),
    ("torch", "CharStorage"),
    ("torch", "ByteStorage"),
    ("torch", "BoolStorage"),
];

/// The deepest nesting of containers a checkpoint may have (torch.save writes fewer than 10).
pub const MAX_DEPTH: u32 = 100;
/// The most values a pickle may build, memo copies included (a state_dict has thousands).
pub const MAX_VALUES: u64 = 1_000_000;

/// A value's nesting depth and how many values it holds, kept beside it so limits are checked
/// as the graph is built (never by walking it, which a hostile pickle could make quadratic).
#[derive(Clone, Copy)]
struct Size {
    depth: u32,
    values: u64,
}

const LEAF: Size = Size { depth: 1, values: 1 };

enum Item {
    Mark,
    V(Value, Size),
}

/// The size of a container holding values of `sizes`.
fn container<'a>(sizes: impl Iterator<Item = &'a Size>) -> Result<Size, String> {
    let mut s = LEAF;
    for c in sizes {
        s.depth = s.depth.max(c.depth + 1);
        s.values = s.values.saturating_add(c.values);
    }
    if s.depth > MAX_DEPTH {
        return Err(format!("pickle nests containers deeper than {MAX_DEPTH} levels"));
    }
    Ok(s)
}

/// Parses a pickle; errors are plain messages for the caller to wrap with the file name.
pub fn unpickle(data: &[u8]) -> Result<Value, String> {
    let mut stack: Vec<Item> = Vec::new();
    let mut memo: HashMap<u32, (Value, Size)> = HashMap::new();
    let mut pos = 0usize;
    // values built so far, memo copies included
    let mut built = 0u64;
    macro_rules! charge {
        ($n:expr) => {{
            built = built.saturating_add($n);
            if built > MAX_VALUES {
                return Err(format!("pickle builds more than {MAX_VALUES} values (a memo bomb?)"));
            }
        }};
    }
    macro_rules! leaf {
        ($v:expr) => {{
            charge!(1);
            stack.push(Item::V($v, LEAF))
        }};
    }
    macro_rules! take {
        ($n:expr) => {{
            let n = $n;
            if n > data.len() - pos {
                return Err(format!("pickle truncated at byte {pos}"));
            }
            let s = &data[pos..pos + n];
            pos += n;
            s
        }};
    }
    macro_rules! u32le {
        () => {{
            let b = take!(4);
            u32::from_le_bytes([b[0], b[1], b[2], b[3]])
        }};
    }
    let pop = |stack: &mut Vec<Item>| -> Result<(Value, Size), String> {
        match stack.pop() {
            Some(Item::V(v, s)) => Ok((v, s)),
            _ => Err("pickle stack underflow".to_string()),
        }
    };
    let pop_mark = |stack: &mut Vec<Item>| -> Result<(Vec<Value>, Vec<Size>), String> {
        let (mut items, mut sizes) = (Vec::new(), Vec::new());
        loop {
            match stack.pop() {
                Some(Item::Mark) => break,
                Some(Item::V(v, s)) => {
                    items.push(v);
                    sizes.push(s);
                }
                None => return Err("pickle MARK missing".to_string()),
            }
        }
        items.reverse();
        Ok((items, sizes))
    };
    // adds values to the container on top of the stack
    fn grow<'a>(stack: &'a mut [Item], added: &[Size]) -> Result<&'a mut Value, String> {
        match stack.last_mut() {
            Some(Item::V(v, s)) => {
                let mut grown = container(added.iter())?;
                grown.depth = grown.depth.max(s.depth);
                grown.values = s.values.saturating_add(grown.values - 1);
                *s = grown;
                Ok(v)
            }
            _ => Err("pickle stack underflow".to_string()),
        }
    }
    loop {
        let op = take!(1)[0];
        match op {
            0x80 => {
                take!(1);
            } // PROTO
            0x95 => {
                take!(8);
            } // FRAME
            b'.' => return pop(&mut stack).map(|(v, _)| v), // STOP
            b'(' => stack.push(Item::Mark),
            b'}' => leaf!(Value::Dict(Vec::new())),
            b']' => leaf!(Value::List(Vec::new())),
            b')' => leaf!(Value::Tuple(Vec::new())),
            b'N' => leaf!(Value::None),
            0x88 => leaf!(Value::Bool(true)),
            0x89 => leaf!(Value::Bool(false)),
            b'K' => {
                let v = take!(1)[0] as i64;
                leaf!(Value::Int(v))
            }
            b'M' => {
                let b = take!(2);
                leaf!(Value::Int(u16::from_le_bytes([b[0], b[1]]) as i64))
            }
            b'J' => {
                let v = u32le!() as i32 as i64;
                leaf!(Value::Int(v))
            }
            0x8a => {
                // LONG1
                let n = take!(1)[0] as usize;
                let b = take!(n);
                if n > 8 {
                    return Err("pickle integer wider than 64 bits".into());
                }
                let mut buf = if b.last().is_some_and(|&x| x & 0x80 != 0) { [0xffu8; 8] } else { [0u8; 8] };
                buf[..n].copy_from_slice(b);
                leaf!(Value::Int(i64::from_le_bytes(buf)))
            }
            b'G' => {
                let b = take!(8);
                leaf!(Value::Float(f64::from_be_bytes(b.try_into().unwrap())))
            }
            b'X' => {
                let n = u32le!() as usize;
                let s = std::str::from_utf8(take!(n)).map_err(|_| "pickle string is not UTF-8".to_string())?;
                leaf!(Value::Str(s.to_string()))
            }
            0x8c => {
                // SHORT_BINUNICODE
                let n = take!(1)[0] as usize;
                let s = std::str::from_utf8(take!(n)).map_err(|_| "pickle string is not UTF-8".to_string())?;
                leaf!(Value::Str(s.to_string()))
            }
            b'U' => {
                // SHORT_BINSTRING
                let n = take!(1)[0] as usize;
                let s = String::from_utf8_lossy(take!(n)).into_owned();
                leaf!(Value::Str(s))
            }
            b'C' => {
                let n = take!(1)[0] as usize;
                leaf!(Value::Bytes(take!(n).to_vec()))
            }
            b'B' => {
                let n = u32le!() as usize;
                leaf!(Value::Bytes(take!(n).to_vec()))
            }
            b'c' => {
                // GLOBAL "module\nname\n"
                let line = |pos: &mut usize| -> Result<String, String> {
                    let start = *pos;
                    while *pos < data.len() && data[*pos] != b'\n' {
                        *pos += 1;
                    }
                    if *pos >= data.len() {
                        return Err("pickle GLOBAL truncated".into());
                    }
                    let s = String::from_utf8_lossy(&data[start..*pos]).into_owned();
                    *pos += 1;
                    Ok(s)
                };
                let module = line(&mut pos)?;
                let name = line(&mut pos)?;
                if !ALLOWED_GLOBALS.iter().any(|(m, n)| *m == module && *n == name) {
                    return Err(format!(
                        "refusing pickled global {module}.{name}: only tensors and plain containers are accepted"
                    ));
                }
                leaf!(Value::Global(module, name))
            }
            0x93 => {
                // STACK_GLOBAL
                let (name, _) = pop(&mut stack)?;
                let (module, _) = pop(&mut stack)?;
                let (Value::Str(module), Value::Str(name)) = (module, name) else {
                    return Err("pickle STACK_GLOBAL needs two strings".into());
                };
                if !ALLOWED_GLOBALS.iter().any(|(m, n)| *m == module && *n == name) {
                    return Err(format!(
                        "refusing pickled global {module}.{name}: only tensors and plain containers are accepted"
                    ));
                }
                leaf!(Value::Global(module, name))
            }
            b'q' => {
                let k = take!(1)[0] as u32;
                let v = match stack.last() {
                    Some(Item::V(v, s)) => (v.clone(), *s),
                    _ => return Err("pickle BINPUT on empty stack".into()),
                };
                charge!(v.1.values);
                memo.insert(k, v);
            }
            b'r' => {
                let k = u32le!();
                let v = match stack.last() {
                    Some(Item::V(v, s)) => (v.clone(), *s),
                    _ => return Err("pickle LONG_BINPUT on empty stack".into()),
                };
                charge!(v.1.values);
                memo.insert(k, v);
            }
            0x94 => {
                // MEMOIZE
                let k = memo.len() as u32;
                let v = match stack.last() {
                    Some(Item::V(v, s)) => (v.clone(), *s),
                    _ => return Err("pickle MEMOIZE on empty stack".into()),
                };
                charge!(v.1.values);
                memo.insert(k, v);
            }
            b'h' => {
                let k = take!(1)[0] as u32;
                let (v, size) = memo.get(&k).ok_or(format!("pickle memo {k} missing"))?;
                charge!(size.values);
                stack.push(Item::V(v.clone(), *size))
            }
            b'j' => {
                let k = u32le!();
                let (v, size) = memo.get(&k).ok_or(format!("pickle memo {k} missing"))?;
                charge!(size.values);
                stack.push(Item::V(v.clone(), *size))
            }
            b't' => {
                let (items, sizes) = pop_mark(&mut stack)?;
                charge!(1);
                stack.push(Item::V(Value::Tuple(items), container(sizes.iter())?))
            }
            0x85 => {
                let (a, sa) = pop(&mut stack)?;
                charge!(1);
                stack.push(Item::V(Value::Tuple(vec![a]), container([sa].iter())?))
            }
            0x86 => {
                let (b, sb) = pop(&mut stack)?;
                let (a, sa) = pop(&mut stack)?;
                charge!(1);
                stack.push(Item::V(Value::Tuple(vec![a, b]), container([sa, sb].iter())?))
            }
            0x87 => {
                let (c, sc) = pop(&mut stack)?;
                let (b, sb) = pop(&mut stack)?;
                let (a, sa) = pop(&mut stack)?;
                charge!(1);
                stack.push(Item::V(Value::Tuple(vec![a, b, c]), container([sa, sb, sc].iter())?))
            }
            b'a' => {
                let (v, sv) = pop(&mut stack)?;
                match grow(&mut stack, &[sv])? {
                    Value::List(l) => l.push(v),
                    _ => return Err("pickle APPEND without a list".into()),
                }
            }
            b'e' => {
                let (items, sizes) = pop_mark(&mut stack)?;
                match grow(&mut stack, &sizes)? {
                    Value::List(l) => l.extend(items),
                    _ => return Err("pickle APPENDS without a list".into()),
                }
            }
            b's' => {
                let (v, sv) = pop(&mut stack)?;
                let (k, sk) = pop(&mut stack)?;
                match grow(&mut stack, &[sk, sv])? {
                    Value::Dict(d) => d.push((k, v)),
                    _ => return Err("pickle SETITEM without a dict".into()),
                }
            }
            b'u' => {
                let (items, sizes) = pop_mark(&mut stack)?;
                if items.len() % 2 != 0 {
                    return Err("pickle SETITEMS with an odd item count".into());
                }
                match grow(&mut stack, &sizes)? {
                    Value::Dict(d) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    _ => return Err("pickle SETITEMS without a dict".into()),
                }
            }
            b'Q' => {
                // BINPERSID: ('storage', StorageType, key, location, numel)
                let (pid, _) = pop(&mut stack)?;
                let Value::Tuple(t) = pid else { return Err("pickle persistent id is not a tuple".into()) };
                match t.as_slice() {
                    [Value::Str(kind), Value::Global(_, ty), Value::Str(key), ..] if kind == "storage" => {
                        let dtype = ty.trim_end_matches("Storage").to_string();
                        leaf!(Value::Storage { dtype, key: key.clone() })
                    }
                    _ => return Err("pickle persistent id is not a torch storage".into()),
                }
            }
            b'R' => {
                let (args, _) = pop(&mut stack)?;
                let (func, _) = pop(&mut stack)?;
                let Value::Tuple(args) = args else { return Err("pickle REDUCE arguments are not a tuple".into()) };
                let v = match &func {
                    Value::Global(m, n) if m == "collections" && n == "OrderedDict" => Value::Dict(Vec::new()),
                    Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_tensor_v2" => rebuild_tensor(&args)?,
                    Value::Global(m, n) if m == "torch._utils" && n == "_rebuild_parameter" => {
                        args.into_iter().next().ok_or("pickle _rebuild_parameter without a tensor")?
                    }
                    other => return Err(format!("pickle calls {other:?}, which is not allowed")),
                };
                leaf!(v)
            }
            b'b' => {
                // BUILD: state for the object below; OrderedDict metadata is ignored
                pop(&mut stack)?;
                if !matches!(stack.last(), Some(Item::V(..))) {
                    return Err("pickle BUILD without an object".into());
                }
            }
            other => return Err(format!("unsupported pickle opcode 0x{other:02x} at byte {}", pos - 1)),
        }
    }
}

fn as_usizes(v: &Value) -> Result<Vec<usize>, String> {
    match v {
        Value::Tuple(items) | Value::List(items) => items
            .iter()
            .map(|x| match x {
                Value::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err("tensor size or stride is not a non-negative integer".to_string()),
            })
            .collect(),
        _ => Err("tensor size or stride is not a tuple".into()),
    }
}

fn rebuild_tensor(args: &[Value]) -> Result<Value, String> {
    let [Value::Storage { dtype, key }, Value::Int(offset), size, stride, ..] = args else {
        return Err("pickle _rebuild_tensor_v2 arguments are not (storage, offset, size, stride, ...)".into());
    };
    if *offset < 0 {
        return Err("negative tensor storage offset".into());
    }
    Ok(Value::Tensor(TensorRef {
        dtype: dtype.clone(),
        key: key.clone(),
        offset: *offset as usize,
        shape: as_usizes(size)?,
        stride: as_usizes(stride)?,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_arbitrary_globals() {
        // pickle.dumps(os.system) under protocol 2: c posix\nsystem\n.
        let evil = b"\x80\x02cposix\nsystem\nq\x00.";
        let e = unpickle(evil).unwrap_err();
        assert!(e.contains("refusing pickled global posix.system"), "{e}");
        let reduce = b"\x80\x02ccollections\nOrderedDict\nq\x00)R.";
        assert_eq!(unpickle(reduce).unwrap(), Value::Dict(vec![]));
    }

    #[test]
    fn plain_containers() {
        // pickle.dumps({'a': [1, 2.5, 'x'], 'b': (True, None)}, protocol=2)
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01G@\x04\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03eX\x01\x00\x00\x00bq\x04\x88N\x86q\x05u.";
        let v = unpickle(p).unwrap();
        assert_eq!(v.get("a"), Some(&Value::List(vec![Value::Int(1), Value::Float(2.5), Value::Str("x".into())])));
        assert_eq!(v.get("b"), Some(&Value::Tuple(vec![Value::Bool(true), Value::None])));
        assert!(unpickle(b"\x80\x02}q\x00(").is_err());
    }

    #[test]
    fn deep_nesting_and_memo_bombs_are_refused_cheaply() {
        // None wrapped in 100 000 one-tuples: a stack overflow for a recursive reader
        let mut deep = b"\x80\x02N".to_vec();
        deep.extend(std::iter::repeat_n(0x85u8, 100_000));
        deep.push(b'.');
        let e = unpickle(&deep).unwrap_err();
        assert!(e.contains("deeper than 100"), "{e}");
        // each level memoizes a pair of the previous one: 2^60 values from 300 bytes
        let mut bomb = b"\x80\x02Nq\x00".to_vec();
        for k in 0..60u8 {
            bomb.extend_from_slice(&[b'h', k, b'h', k, 0x86, b'q', k + 1]);
        }
        bomb.push(b'.');
        let t = std::time::Instant::now();
        let e = unpickle(&bomb).unwrap_err();
        assert!(e.contains("memo bomb"), "{e}");
        assert!(t.elapsed() < std::time::Duration::from_secs(5), "{:?}", t.elapsed());
        // lengths beyond the data
        for p in [&b"\x80\x02X\xff\xff\xff\xff"[..], b"\x80\x02B\xff\xff\xff\x7f", b"\x80\x02\x8a\xff"] {
            assert!(unpickle(p).unwrap_err().contains("truncated"), "{p:?}");
        }
    }
}
