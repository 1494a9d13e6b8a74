//! trajectory.parquet: the same columns as the CSV (t, error, error_i, then every estimate,
//! optional where a row keeps none), written in row groups of at most [`GROUP_BYTES`] of values,
//! zstd-compressed, plain-encoded (no dictionary). What is buffered is one row group; the footer
//! is written at the end.

use std::fs::File;
use std::sync::Arc;

use parquet::basic::{Compression, Repetition, Type as Physical, ZstdLevel};
use parquet::data_type::DoubleType;
use parquet::errors::ParquetError;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::file::writer::SerializedFileWriter;
use parquet::schema::types::Type;

/// The values one row group buffers at most, in bytes.
pub const GROUP_BYTES: usize = 1 << 20;

/// The most columns a Parquet trajectory has: its writer holds metadata for each column of each
/// row group until the end, which would grow with the run for a wide one (N players' estimates
/// of n actions are N n columns). `auto` writes CSV beyond it.
pub const MAX_COLUMNS: usize = 1024;

pub(super) struct ParquetTrajectory {
    w: Option<SerializedFileWriter<File>>,
    /// Columns t, error, error_1..N: one value a row.
    dense: Vec<Vec<f64>>,
    /// The estimate columns: values of the rows that keep them, and one definition level a row.
    sparse: Vec<Vec<f64>>,
    defined: Vec<i16>,
    buffered: usize,
}

impl ParquetTrajectory {
    pub(super) fn create(file: File, header: &[String], players: usize) -> Result<Self, ParquetError> {
        let dense = 2 + players;
        let fields = header
            .iter()
            .enumerate()
            .map(|(i, name)| {
                let rep = if i < dense { Repetition::REQUIRED } else { Repetition::OPTIONAL };
                Type::primitive_type_builder(name, Physical::DOUBLE).with_repetition(rep).build().map(Arc::new)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let schema = Arc::new(Type::group_type_builder("trajectory").with_fields(fields).build()?);
        // No dictionary: doubles rarely repeat, and each column would buffer one as it tries.
        // Statistics per chunk and no offset index: the writer keeps what goes in the footer for
        // every column of every row group until it closes the file.
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(ZstdLevel::try_new(3)?))
            .set_dictionary_enabled(false)
            .set_statistics_enabled(EnabledStatistics::Chunk)
            .set_offset_index_disabled(true)
            .build();
        let w = SerializedFileWriter::new(file, schema, Arc::new(props))?;
        Ok(Self {
            w: Some(w),
            dense: vec![Vec::new(); dense],
            sparse: vec![Vec::new(); header.len() - dense],
            defined: Vec::new(),
            buffered: 0,
        })
    }

    /// One row: t, total error, the players' errors, and the estimates if it keeps them.
    pub(super) fn row(&mut self, t: f64, error: f64, errors: &[f64], estimates: Option<&[f64]>) -> Result<(), ParquetError> {
        for (col, v) in self.dense.iter_mut().zip([t, error].iter().chain(errors)) {
            col.push(*v);
        }
        self.defined.push(estimates.is_some() as i16);
        if let Some(x) = estimates {
            for (col, v) in self.sparse.iter_mut().zip(x) {
                col.push(*v);
            }
        }
        self.buffered += 8 * (self.dense.len() + estimates.map_or(0, <[f64]>::len));
        if self.buffered >= GROUP_BYTES {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes the buffered rows as one row group.
    fn flush(&mut self) -> Result<(), ParquetError> {
        if self.defined.is_empty() {
            return Ok(());
        }
        let w = self.w.as_mut().ok_or_else(|| ParquetError::General("the file is closed".into()))?;
        let mut group = w.next_row_group()?;
        let mut i = 0;
        while let Some(mut col) = group.next_column()? {
            let typed = col.typed::<DoubleType>();
            if i < self.dense.len() {
                typed.write_batch(&self.dense[i], None, None)?;
            } else {
                typed.write_batch(&self.sparse[i - self.dense.len()], Some(&self.defined), None)?;
            }
            col.close()?;
            i += 1;
        }
        group.close()?;
        self.dense.iter_mut().chain(self.sparse.iter_mut()).for_each(Vec::clear);
        self.defined.clear();
        self.buffered = 0;
        Ok(())
    }

    /// The last row group and the footer.
    pub(super) fn finish(&mut self) -> Result<(), ParquetError> {
        let flushed = self.flush();
        // Closed even when the last group failed: the groups written before stay readable.
        let closed = self.w.take().map_or(Ok(()), |w| w.close().map(drop));
        flushed.and(closed)
    }
}

impl Drop for ParquetTrajectory {
    /// A writer dropped unfinished (an error's early return, a panic unwinding) still leaves a
    /// file with its footer.
    fn drop(&mut self) {
        if self.w.is_some() {
            let _ = self.finish();
        }
    }
}
