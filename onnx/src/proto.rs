//! A minimal, bounds-checked reader (and, for tests and fixtures, writer) of the parts of the ONNX
//! protobuf (`ModelProto`) that the contract check needs: metadata, graph inputs and outputs with
//! their element types and shapes, the operator types used, and the opset imports.
//!
//! Reading is engine independent (ort-tract implements no metadata API), never panics on malformed
//! bytes, and returns a short description of what was wrong.

use std::collections::BTreeMap;

/// One dimension of a graph input or output as declared in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Dim {
    /// A fixed size (`dim_value`).
    Fixed(i64),
    /// A named, symbolic size (`dim_param`).
    Symbolic(String),
    /// Neither given.
    Unknown,
}

impl std::fmt::Display for Dim {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Dim::Fixed(v) => write!(f, "{v}"),
            Dim::Symbolic(s) => write!(f, "{s:?}"),
            Dim::Unknown => f.write_str("?"),
        }
    }
}

/// A graph input or output.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValueInfo {
    /// Tensor name.
    pub name: String,
    /// ONNX `TensorProto.DataType` code (1 = float32), 0 if absent or not a tensor.
    pub elem_type: i32,
    /// Declared shape; `None` if the file gives no shape at all.
    pub shape: Option<Vec<Dim>>,
}

/// What the contract check reads from a model file.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ModelInfo {
    /// `metadata_props`, key to value.
    pub metadata: BTreeMap<String, String>,
    /// Graph inputs that are not initializers.
    pub inputs: Vec<ValueInfo>,
    /// Graph outputs.
    pub outputs: Vec<ValueInfo>,
    /// `(domain, op_type)` of every node of the main graph, in order, duplicates included.
    pub ops: Vec<(String, String)>,
    /// `(domain, version)` opset imports.
    pub opsets: Vec<(String, i64)>,
    /// `ir_version`.
    pub ir_version: i64,
}

/// ONNX element type name for the codes the contract uses.
pub fn elem_type_name(code: i32) -> &'static str {
    match code {
        1 => "float32",
        2 => "uint8",
        3 => "int8",
        5 => "int16",
        6 => "int32",
        7 => "int64",
        9 => "bool",
        10 => "float16",
        11 => "float64",
        16 => "bfloat16",
        0 => "undefined",
        _ => "other",
    }
}

/// ONNX element type code of a contract dtype name.
pub fn elem_type_code(name: &str) -> Option<i32> {
    Some(match name {
        "float32" | "float" => 1,
        "uint8" => 2,
        "int8" => 3,
        "int16" => 5,
        "int32" => 6,
        "int64" => 7,
        "bool" => 9,
        "float16" => 10,
        "float64" | "double" => 11,
        "bfloat16" => 16,
        _ => return None,
    })
}

enum Field<'a> {
    Varint(u64),
    Fixed64,
    Bytes(&'a [u8]),
    Fixed32,
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn new(buf: &'a [u8]) -> Self {
        Self { buf, pos: 0 }
    }

    fn varint(&mut self) -> Result<u64, String> {
        let mut v: u64 = 0;
        for shift in (0..64).step_by(7) {
            let Some(&b) = self.buf.get(self.pos) else {
                return Err(format!("truncated varint at byte {}", self.pos));
            };
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(format!("varint longer than 10 bytes at byte {}", self.pos))
    }

    fn next(&mut self) -> Result<Option<(u64, Field<'a>)>, String> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let field = key >> 3;
        if field == 0 {
            return Err(format!("field number 0 at byte {}", self.pos));
        }
        let f = match key & 7 {
            0 => Field::Varint(self.varint()?),
            1 => {
                self.take(8)?;
                Field::Fixed64
            }
            2 => {
                let len = self.varint()?;
                let len = usize::try_from(len).map_err(|_| "length overflow".to_string())?;
                Field::Bytes(self.take(len)?)
            }
            5 => {
                let b = self.take(4)?;
                let _ = b;
                Field::Fixed32
            }
            w => return Err(format!("unsupported wire type {w} at byte {}", self.pos)),
        };
        Ok(Some((field, f)))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or_else(|| {
                format!(
                    "field of {n} bytes at byte {} runs past the end ({} bytes)",
                    self.pos,
                    self.buf.len()
                )
            })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }
}

fn string(b: &[u8], what: &str) -> Result<String, String> {
    String::from_utf8(b.to_vec()).map_err(|_| format!("{what} is not UTF-8"))
}

/// Parses the parts of an ONNX `ModelProto` listed in [`ModelInfo`].
pub fn parse_model(bytes: &[u8]) -> Result<ModelInfo, String> {
    let mut info = ModelInfo::default();
    let mut graph: Option<&[u8]> = None;
    let mut r = Reader::new(bytes);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (1, Field::Varint(v)) => info.ir_version = v as i64,
            (7, Field::Bytes(b)) => graph = Some(b),
            (8, Field::Bytes(b)) => info.opsets.push(parse_opset(b)?),
            (14, Field::Bytes(b)) => {
                let (k, v) = parse_entry(b)?;
                info.metadata.insert(k, v);
            }
            _ => {}
        }
    }
    let graph = graph.ok_or("no graph in the model (not an ONNX ModelProto?)")?;
    if info.ir_version <= 0 {
        return Err("no ir_version (not an ONNX ModelProto?)".into());
    }
    let mut initializers = Vec::new();
    let mut inputs = Vec::new();
    let mut r = Reader::new(graph);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (1, Field::Bytes(b)) => info.ops.push(parse_node(b)?),
            (5, Field::Bytes(b)) => initializers.push(parse_tensor_name(b)?),
            (11, Field::Bytes(b)) => inputs.push(parse_value_info(b)?),
            (12, Field::Bytes(b)) => info.outputs.push(parse_value_info(b)?),
            _ => {}
        }
    }
    info.inputs = inputs
        .into_iter()
        .filter(|i| !initializers.contains(&i.name))
        .collect();
    Ok(info)
}

fn parse_opset(b: &[u8]) -> Result<(String, i64), String> {
    let (mut d, mut v) = (String::new(), 0);
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (1, Field::Bytes(s)) => d = string(s, "opset domain")?,
            (2, Field::Varint(x)) => v = x as i64,
            _ => {}
        }
    }
    Ok((d, v))
}

fn parse_entry(b: &[u8]) -> Result<(String, String), String> {
    let (mut k, mut v) = (String::new(), String::new());
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (1, Field::Bytes(s)) => k = string(s, "metadata key")?,
            (2, Field::Bytes(s)) => v = string(s, "metadata value")?,
            _ => {}
        }
    }
    Ok((k, v))
}

fn parse_node(b: &[u8]) -> Result<(String, String), String> {
    let (mut d, mut op) = (String::new(), String::new());
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (4, Field::Bytes(s)) => op = string(s, "op_type")?,
            (7, Field::Bytes(s)) => d = string(s, "node domain")?,
            _ => {}
        }
    }
    Ok((d, op))
}

fn parse_tensor_name(b: &[u8]) -> Result<String, String> {
    let mut name = String::new();
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        if let (8, Field::Bytes(s)) = (field, f) {
            name = string(s, "initializer name")?;
        }
    }
    Ok(name)
}

fn parse_value_info(b: &[u8]) -> Result<ValueInfo, String> {
    let mut vi = ValueInfo {
        name: String::new(),
        elem_type: 0,
        shape: None,
    };
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        match (field, f) {
            (1, Field::Bytes(s)) => vi.name = string(s, "value name")?,
            (2, Field::Bytes(t)) => {
                // TypeProto.tensor_type = 1
                let mut rt = Reader::new(t);
                while let Some((tf, tv)) = rt.next()? {
                    if let (1, Field::Bytes(tt)) = (tf, tv) {
                        let mut rtt = Reader::new(tt);
                        while let Some((ff, fv)) = rtt.next()? {
                            match (ff, fv) {
                                (1, Field::Varint(e)) => vi.elem_type = e as i32,
                                (2, Field::Bytes(shape)) => vi.shape = Some(parse_shape(shape)?),
                                _ => {}
                            }
                        }
                    }
                }
            }
            _ => {}
        }
    }
    Ok(vi)
}

fn parse_shape(b: &[u8]) -> Result<Vec<Dim>, String> {
    let mut dims = Vec::new();
    let mut r = Reader::new(b);
    while let Some((field, f)) = r.next()? {
        if let (1, Field::Bytes(d)) = (field, f) {
            let mut dim = Dim::Unknown;
            let mut rd = Reader::new(d);
            while let Some((df, dv)) = rd.next()? {
                match (df, dv) {
                    (1, Field::Varint(v)) => dim = Dim::Fixed(v as i64),
                    (2, Field::Bytes(s)) => dim = Dim::Symbolic(string(s, "dim_param")?),
                    _ => {}
                }
            }
            dims.push(dim);
        }
    }
    Ok(dims)
}

/// A tiny ONNX writer for tests and fixtures: enough for small graphs of standard operators with
/// float and int64 initializers and int/float/ints attributes.
pub mod build {
    use super::Dim;

    fn varint(out: &mut Vec<u8>, mut v: u64) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                out.push(b);
                return;
            }
            out.push(b | 0x80);
        }
    }
    fn key(out: &mut Vec<u8>, field: u64, wire: u64) {
        varint(out, (field << 3) | wire);
    }
    fn bytes(out: &mut Vec<u8>, field: u64, b: &[u8]) {
        key(out, field, 2);
        varint(out, b.len() as u64);
        out.extend_from_slice(b);
    }
    fn int(out: &mut Vec<u8>, field: u64, v: i64) {
        key(out, field, 0);
        varint(out, v as u64);
    }

    /// A node attribute.
    #[derive(Debug, Clone)]
    pub enum Attr {
        /// INT attribute.
        Int(i64),
        /// FLOAT attribute.
        Float(f32),
        /// INTS attribute.
        Ints(Vec<i64>),
    }

    /// A graph under construction.
    #[derive(Debug, Default, Clone)]
    pub struct Graph {
        nodes: Vec<Vec<u8>>,
        inits: Vec<Vec<u8>>,
        inputs: Vec<Vec<u8>>,
        outputs: Vec<Vec<u8>>,
        metadata: Vec<(String, String)>,
        opset: i64,
    }

    fn value_info(name: &str, elem: i32, shape: &[Dim]) -> Vec<u8> {
        let mut shp = Vec::new();
        for d in shape {
            let mut dim = Vec::new();
            match d {
                Dim::Fixed(v) => int(&mut dim, 1, *v),
                Dim::Symbolic(s) => bytes(&mut dim, 2, s.as_bytes()),
                Dim::Unknown => {}
            }
            bytes(&mut shp, 1, &dim);
        }
        let mut tt = Vec::new();
        int(&mut tt, 1, i64::from(elem));
        bytes(&mut tt, 2, &shp);
        let mut tp = Vec::new();
        bytes(&mut tp, 1, &tt);
        let mut vi = Vec::new();
        bytes(&mut vi, 1, name.as_bytes());
        bytes(&mut vi, 2, &tp);
        vi
    }

    /// Shorthand for a shape of fixed dims.
    pub fn fixed(dims: &[i64]) -> Vec<Dim> {
        dims.iter().map(|&d| Dim::Fixed(d)).collect()
    }

    impl Graph {
        /// An empty graph with default-domain opset `opset`.
        pub fn new(opset: i64) -> Self {
            Self {
                opset,
                ..Self::default()
            }
        }
        /// Adds a graph input with an ONNX element type code (1 = float32).
        pub fn input(&mut self, name: &str, elem: i32, shape: &[Dim]) -> &mut Self {
            self.inputs.push(value_info(name, elem, shape));
            self
        }
        /// Adds a graph output.
        pub fn output(&mut self, name: &str, elem: i32, shape: &[Dim]) -> &mut Self {
            self.outputs.push(value_info(name, elem, shape));
            self
        }
        /// Adds a float32 initializer.
        pub fn init_f32(&mut self, name: &str, dims: &[i64], data: &[f32]) -> &mut Self {
            let mut t = Vec::new();
            for &d in dims {
                int(&mut t, 1, d);
            }
            int(&mut t, 2, 1);
            bytes(&mut t, 8, name.as_bytes());
            let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
            bytes(&mut t, 9, &raw);
            self.inits.push(t);
            self
        }
        /// Adds an int64 initializer.
        pub fn init_i64(&mut self, name: &str, dims: &[i64], data: &[i64]) -> &mut Self {
            let mut t = Vec::new();
            for &d in dims {
                int(&mut t, 1, d);
            }
            int(&mut t, 2, 7);
            bytes(&mut t, 8, name.as_bytes());
            let raw: Vec<u8> = data.iter().flat_map(|v| v.to_le_bytes()).collect();
            bytes(&mut t, 9, &raw);
            self.inits.push(t);
            self
        }
        /// Adds a node of the default domain.
        pub fn node(
            &mut self,
            op: &str,
            inputs: &[&str],
            outputs: &[&str],
            attrs: &[(&str, Attr)],
        ) -> &mut Self {
            let mut n = Vec::new();
            for i in inputs {
                bytes(&mut n, 1, i.as_bytes());
            }
            for o in outputs {
                bytes(&mut n, 2, o.as_bytes());
            }
            bytes(&mut n, 3, format!("n{}", self.nodes.len()).as_bytes());
            bytes(&mut n, 4, op.as_bytes());
            for (name, a) in attrs {
                let mut at = Vec::new();
                bytes(&mut at, 1, name.as_bytes());
                match a {
                    Attr::Int(v) => {
                        int(&mut at, 3, *v);
                        int(&mut at, 20, 2);
                    }
                    Attr::Float(v) => {
                        key(&mut at, 2, 5);
                        at.extend_from_slice(&v.to_le_bytes());
                        int(&mut at, 20, 1);
                    }
                    Attr::Ints(vs) => {
                        for v in vs {
                            int(&mut at, 8, *v);
                        }
                        int(&mut at, 20, 7);
                    }
                }
                bytes(&mut n, 5, &at);
            }
            self.nodes.push(n);
            self
        }
        /// Adds a metadata entry.
        pub fn meta(&mut self, k: &str, v: &str) -> &mut Self {
            self.metadata.push((k.to_string(), v.to_string()));
            self
        }
        /// Serialises the `ModelProto` (IR version 8).
        pub fn to_bytes(&self) -> Vec<u8> {
            let mut g = Vec::new();
            for n in &self.nodes {
                bytes(&mut g, 1, n);
            }
            bytes(&mut g, 2, b"g");
            for t in &self.inits {
                bytes(&mut g, 5, t);
            }
            for i in &self.inputs {
                bytes(&mut g, 11, i);
            }
            for o in &self.outputs {
                bytes(&mut g, 12, o);
            }
            let mut m = Vec::new();
            int(&mut m, 1, 8);
            bytes(&mut m, 2, b"awm-onnx-test");
            bytes(&mut m, 7, &g);
            let mut op = Vec::new();
            bytes(&mut op, 1, b"");
            int(&mut op, 2, self.opset);
            bytes(&mut m, 8, &op);
            for (k, v) in &self.metadata {
                let mut e = Vec::new();
                bytes(&mut e, 1, k.as_bytes());
                bytes(&mut e, 2, v.as_bytes());
                bytes(&mut m, 14, &e);
            }
            m
        }
    }
}
