//! Parquet tables through the parquet crate's low-level (non-arrow) API: a column model of the few
//! shapes the dataset needs, a streaming writer (one row group per [`TableWriter::write`]) and
//! row-wise reading.
//!
//! Shapes and their parquet schema (what pyarrow and Hugging Face `datasets` read back):
//! * [`Col::I64`], [`Col::F32`], [`Col::Str`]: a required primitive (`int64`, `float`, `binary`
//!   with the String logical type).
//! * [`Col::F32List`]: `required group (LIST) { repeated group list { required float element } }`,
//!   every row the same width (read as `list<float>`, which `datasets` casts to its fixed-length
//!   `Sequence`).
//! * [`Col::StrList`]: the same with string elements, rows of any length.
//! * [`Col::Image`]: `required group { optional binary bytes; optional binary path (String) }`,
//!   `datasets.Image()`'s storage, with the PNG in `bytes` and `path` null.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parquet::basic::{LogicalType, Repetition, Type as PhysicalType};
use parquet::data_type::{ByteArray, ByteArrayType, FloatType, Int64Type};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::file::reader::{FileReader, SerializedFileReader};
use parquet::file::writer::SerializedFileWriter;
use parquet::record::{Field, Row};
use parquet::schema::types::{ColumnPath, Type, TypePtr};

use crate::error::{RecordError, Result};

/// One column's values for a batch of rows.
#[derive(Debug, Clone)]
pub enum Col {
    /// `int64`.
    I64(Vec<i64>),
    /// `float32`.
    F32(Vec<f32>),
    /// UTF-8 string.
    Str(Vec<String>),
    /// A list of strings per row.
    StrList(Vec<Vec<String>>),
    /// `width` floats per row, row-major.
    F32List {
        /// Values per row.
        width: usize,
        /// `rows * width` values.
        values: Vec<f32>,
    },
    /// Encoded image bytes (PNG) per row.
    Image(Vec<Vec<u8>>),
}

impl Col {
    /// Rows held.
    pub fn rows(&self) -> usize {
        match self {
            Col::I64(v) => v.len(),
            Col::F32(v) => v.len(),
            Col::Str(v) => v.len(),
            Col::StrList(v) => v.len(),
            Col::F32List { width, values } => values.len().checked_div(*width).unwrap_or(0),
            Col::Image(v) => v.len(),
        }
    }

    /// An empty column of the same shape.
    pub fn empty_like(&self) -> Col {
        match self {
            Col::I64(_) => Col::I64(Vec::new()),
            Col::F32(_) => Col::F32(Vec::new()),
            Col::Str(_) => Col::Str(Vec::new()),
            Col::StrList(_) => Col::StrList(Vec::new()),
            Col::F32List { width, .. } => Col::F32List {
                width: *width,
                values: Vec::new(),
            },
            Col::Image(_) => Col::Image(Vec::new()),
        }
    }

    fn schema(&self, name: &str) -> parquet::errors::Result<TypePtr> {
        let prim = |n: &str, t: PhysicalType, rep: Repetition, string: bool| {
            let mut b = Type::primitive_type_builder(n, t).with_repetition(rep);
            if string {
                b = b.with_logical_type(Some(LogicalType::String));
            }
            b.build().map(Arc::new)
        };
        let list = |element: TypePtr| -> parquet::errors::Result<TypePtr> {
            let inner = Type::group_type_builder("list")
                .with_repetition(Repetition::REPEATED)
                .with_fields(vec![element])
                .build()?;
            Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_logical_type(Some(LogicalType::List))
                .with_fields(vec![Arc::new(inner)])
                .build()
                .map(Arc::new)
        };
        match self {
            Col::I64(_) => prim(name, PhysicalType::INT64, Repetition::REQUIRED, false),
            Col::F32(_) => prim(name, PhysicalType::FLOAT, Repetition::REQUIRED, false),
            Col::Str(_) => prim(name, PhysicalType::BYTE_ARRAY, Repetition::REQUIRED, true),
            Col::StrList(_) => list(prim(
                "element",
                PhysicalType::BYTE_ARRAY,
                Repetition::REQUIRED,
                true,
            )?),
            Col::F32List { .. } => list(prim(
                "element",
                PhysicalType::FLOAT,
                Repetition::REQUIRED,
                false,
            )?),
            Col::Image(_) => Type::group_type_builder(name)
                .with_repetition(Repetition::REQUIRED)
                .with_fields(vec![
                    prim(
                        "bytes",
                        PhysicalType::BYTE_ARRAY,
                        Repetition::OPTIONAL,
                        false,
                    )?,
                    prim("path", PhysicalType::BYTE_ARRAY, Repetition::OPTIONAL, true)?,
                ])
                .build()
                .map(Arc::new),
        }
    }
}

/// A parquet file being written, one row group per [`write`](Self::write).
pub struct TableWriter {
    path: PathBuf,
    names: Vec<String>,
    writer: SerializedFileWriter<File>,
}

impl std::fmt::Debug for TableWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TableWriter")
            .field("path", &self.path)
            .field("columns", &self.names)
            .finish_non_exhaustive()
    }
}

impl TableWriter {
    /// Creates `path` (truncating it) with the schema of `columns` (their values are not written)
    /// and the given key-value metadata (e.g. pandas' index description).
    pub fn create(
        path: &Path,
        columns: &[(&str, Col)],
        metadata: Vec<(String, String)>,
    ) -> Result<Self> {
        let pq = |e| RecordError::parquet(path, e);
        let fields = columns
            .iter()
            .map(|(n, c)| c.schema(n))
            .collect::<parquet::errors::Result<Vec<_>>>()
            .map_err(pq)?;
        let schema = Type::group_type_builder("schema")
            .with_fields(fields)
            .build()
            .map_err(pq)?;
        let mut props = WriterProperties::builder().set_created_by(format!(
            "awm-record {} (parquet-rs)",
            env!("CARGO_PKG_VERSION")
        ));
        if !metadata.is_empty() {
            props = props.set_key_value_metadata(Some(
                metadata
                    .into_iter()
                    .map(|(k, v)| KeyValue::new(k, v))
                    .collect(),
            ));
        }
        for (n, c) in columns {
            if matches!(c, Col::Image(_)) {
                props = props.set_column_dictionary_enabled(
                    ColumnPath::new(vec![n.to_string(), "bytes".into()]),
                    false,
                );
            }
        }
        let file = File::create(path).map_err(|e| RecordError::io(path, "create", e))?;
        let writer = SerializedFileWriter::new(file, Arc::new(schema), Arc::new(props.build()))
            .map_err(pq)?;
        Ok(Self {
            path: path.to_path_buf(),
            names: columns.iter().map(|(n, _)| n.to_string()).collect(),
            writer,
        })
    }

    /// Writes one row group; `columns` in the order given to [`create`](Self::create), all of
    /// the same row count.
    pub fn write(&mut self, columns: &[Col]) -> Result<()> {
        let path = self.path.clone();
        let pq = |e| RecordError::parquet(&path, e);
        let rows = columns.first().map_or(0, Col::rows);
        if columns.len() != self.names.len() || columns.iter().any(|c| c.rows() != rows) {
            return Err(RecordError::Invalid {
                what: path.display().to_string(),
                message: "a row group's columns differ in count or length".into(),
            });
        }
        if rows == 0 {
            return Ok(());
        }
        let mut rg = self.writer.next_row_group().map_err(pq)?;
        for col in columns {
            match col {
                Col::I64(v) => {
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<Int64Type>()
                        .write_batch(v, None, None)
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
                Col::F32(v) => {
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<FloatType>()
                        .write_batch(v, None, None)
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
                Col::Str(v) => {
                    let vals: Vec<ByteArray> =
                        v.iter().map(|s| ByteArray::from(s.as_str())).collect();
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, None, None)
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
                Col::StrList(rows) => {
                    let mut vals = Vec::new();
                    let (mut def, mut rep) = (Vec::new(), Vec::new());
                    for r in rows {
                        if r.is_empty() {
                            def.push(0);
                            rep.push(0);
                        }
                        for (i, s) in r.iter().enumerate() {
                            vals.push(ByteArray::from(s.as_str()));
                            def.push(1);
                            rep.push(i16::from(i > 0));
                        }
                    }
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&def), Some(&rep))
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
                Col::F32List { width, values } => {
                    let def = vec![1i16; values.len()];
                    let rep: Vec<i16> = (0..values.len())
                        .map(|i| i16::from(i % width != 0))
                        .collect();
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<FloatType>()
                        .write_batch(values, Some(&def), Some(&rep))
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
                Col::Image(imgs) => {
                    let vals: Vec<ByteArray> =
                        imgs.iter().map(|b| ByteArray::from(b.clone())).collect();
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<ByteArrayType>()
                        .write_batch(&vals, Some(&vec![1; vals.len()]), None)
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                    let mut w = rg.next_column().map_err(pq)?.expect("schema column");
                    w.typed::<ByteArrayType>()
                        .write_batch(&[], Some(&vec![0; imgs.len()]), None)
                        .map_err(pq)?;
                    w.close().map_err(pq)?;
                }
            }
        }
        rg.close().map_err(pq)?;
        self.writer
            .flush()
            .map_err(|e| RecordError::io(&path, "flush", e))?;
        Ok(())
    }

    /// Writes the footer and fsyncs the file.
    pub fn finish(mut self) -> Result<()> {
        // finish() writes the footer and flushes the buffer into the file.
        let path = self.path.clone();
        self.writer
            .finish()
            .map_err(|e| RecordError::parquet(&path, e))?;
        self.writer
            .inner()
            .sync_all()
            .map_err(|e| RecordError::io(&path, "fsync", e))
    }
}

/// Writes a whole table in one row group and fsyncs it.
pub fn write_table(
    path: &Path,
    columns: &[(&str, Col)],
    metadata: Vec<(String, String)>,
) -> Result<()> {
    let mut w = TableWriter::create(path, columns, metadata)?;
    let cols: Vec<Col> = columns.iter().map(|(_, c)| c.clone()).collect();
    w.write(&cols)?;
    w.finish()
}

/// An opened parquet file.
pub struct TableReader {
    path: PathBuf,
    reader: SerializedFileReader<File>,
}

impl std::fmt::Debug for TableReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TableReader")
            .field("path", &self.path)
            .finish_non_exhaustive()
    }
}

impl TableReader {
    /// Opens `path` (reads its footer: a truncated file fails here).
    pub fn open(path: &Path) -> Result<Self> {
        if !path.exists() {
            return Err(RecordError::Missing {
                path: path.to_path_buf(),
                what: "parquet table",
            });
        }
        let file = File::open(path).map_err(|e| RecordError::io(path, "open", e))?;
        let reader = SerializedFileReader::new(file).map_err(|e| RecordError::parquet(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            reader,
        })
    }

    /// Rows in the file, from its footer.
    pub fn num_rows(&self) -> i64 {
        self.reader.metadata().file_metadata().num_rows()
    }

    /// The top-level column names.
    pub fn column_names(&self) -> Vec<String> {
        self.reader
            .metadata()
            .file_metadata()
            .schema()
            .get_fields()
            .iter()
            .map(|f| f.name().to_string())
            .collect()
    }

    /// A key of the file's key-value metadata.
    pub fn metadata_value(&self, key: &str) -> Option<String> {
        self.reader
            .metadata()
            .file_metadata()
            .key_value_metadata()?
            .iter()
            .find(|kv| kv.key == key)
            .and_then(|kv| kv.value.clone())
    }

    /// Calls `f` with each row, reading only the top-level columns named in `columns`
    /// (all when `None`); fails if one of them is missing.
    pub fn for_each_row(
        &self,
        columns: Option<&[&str]>,
        mut f: impl FnMut(usize, RowView<'_>) -> Result<()>,
    ) -> Result<()> {
        let schema = self.reader.metadata().file_metadata().schema();
        let projection = match columns {
            None => None,
            Some(names) => {
                let mut fields = Vec::new();
                for n in names {
                    let field = schema
                        .get_fields()
                        .iter()
                        .find(|t| t.name() == *n)
                        .ok_or_else(|| RecordError::field(&self.path, *n, "column missing"))?;
                    fields.push(field.clone());
                }
                Some(
                    Type::group_type_builder("schema")
                        .with_fields(fields)
                        .build()
                        .map_err(|e| RecordError::parquet(&self.path, e))?,
                )
            }
        };
        let rows = self
            .reader
            .get_row_iter(projection)
            .map_err(|e| RecordError::parquet(&self.path, e))?;
        for (i, row) in rows.enumerate() {
            let row = row.map_err(|e| RecordError::parquet(&self.path, e))?;
            f(
                i,
                RowView {
                    path: &self.path,
                    index: i,
                    row: &row,
                },
            )?;
        }
        Ok(())
    }
}

/// One row, with typed getters whose errors name the file, the row and the column.
#[derive(Debug)]
pub struct RowView<'a> {
    path: &'a Path,
    index: usize,
    row: &'a Row,
}

impl RowView<'_> {
    fn get(&self, name: &str) -> Result<&Field> {
        self.row
            .get_column_iter()
            .find(|(n, _)| n.as_str() == name)
            .map(|(_, f)| f)
            .ok_or_else(|| RecordError::field(self.path, name, "column missing"))
    }

    fn bad(&self, name: &str, want: &str, got: &Field) -> RecordError {
        RecordError::field(
            self.path,
            name,
            format!("row {}: expected {want}, found {got:?}", self.index),
        )
    }

    /// An integer column (int64 or int32).
    pub fn i64(&self, name: &str) -> Result<i64> {
        match self.get(name)? {
            Field::Long(v) => Ok(*v),
            Field::Int(v) => Ok(i64::from(*v)),
            f => Err(self.bad(name, "an integer", f)),
        }
    }

    /// A float column (float32 or float64).
    pub fn f64(&self, name: &str) -> Result<f64> {
        match self.get(name)? {
            Field::Float(v) => Ok(f64::from(*v)),
            Field::Double(v) => Ok(*v),
            f => Err(self.bad(name, "a float", f)),
        }
    }

    /// A string column.
    pub fn str(&self, name: &str) -> Result<String> {
        match self.get(name)? {
            Field::Str(s) => Ok(s.clone()),
            f => Err(self.bad(name, "a string", f)),
        }
    }

    /// A list-of-strings column.
    pub fn str_list(&self, name: &str) -> Result<Vec<String>> {
        match self.get(name)? {
            Field::ListInternal(l) => l
                .elements()
                .iter()
                .map(|e| match e {
                    Field::Str(s) => Ok(s.clone()),
                    f => Err(self.bad(name, "string elements", f)),
                })
                .collect(),
            f => Err(self.bad(name, "a list of strings", f)),
        }
    }

    /// A list-of-floats column of exactly `width` values.
    pub fn f32_list(&self, name: &str, width: usize) -> Result<Vec<f32>> {
        let v: Vec<f32> = match self.get(name)? {
            Field::ListInternal(l) => l
                .elements()
                .iter()
                .map(|e| match e {
                    Field::Float(x) => Ok(*x),
                    Field::Double(x) => Ok(*x as f32),
                    f => Err(self.bad(name, "float elements", f)),
                })
                .collect::<Result<_>>()?,
            f => return Err(self.bad(name, "a list of floats", f)),
        };
        if v.len() != width {
            return Err(RecordError::field(
                self.path,
                name,
                format!(
                    "row {}: {} values, the feature has {width}",
                    self.index,
                    v.len()
                ),
            ));
        }
        Ok(v)
    }

    /// The encoded bytes of an image column (`{bytes, path}`).
    pub fn image_bytes(&self, name: &str) -> Result<Vec<u8>> {
        match self.get(name)? {
            Field::Group(g) => match g.get_column_iter().find(|(n, _)| n.as_str() == "bytes") {
                Some((_, Field::Bytes(b))) => Ok(b.data().to_vec()),
                Some((_, f)) => Err(self.bad(name, "image bytes", f)),
                None => Err(RecordError::field(
                    self.path,
                    format!("{name}.bytes"),
                    "missing",
                )),
            },
            f => Err(self.bad(name, "an image struct {bytes, path}", f)),
        }
    }
}
