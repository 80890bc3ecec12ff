//! infer's per-frame trace (`gatelight stage infer --trace FILE`): what the detector
//! output for each frame and with which model, so that a run can be scored afterwards on
//! exactly what flew (the lights-down scenario's live AP). One CSV line per frame:
//! `seq,frame,model_version,model_generation,latency_ns,swap,o0..oN` with the raw output
//! grid in row-major cell order.

use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum TraceError {
    #[error("{path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}, line {line}: {message}", path = path.display())]
    Parse {
        path: PathBuf,
        line: usize,
        message: String,
    },
}

/// One frame as infer saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct TraceRow {
    pub seq: u64,
    pub frame: u32,
    pub model_version: u64,
    pub model_generation: u64,
    pub latency_ns: u64,
    /// A model was being built or swapped in while this frame was processed.
    pub swap: bool,
    pub output: Vec<f32>,
}

pub struct TraceWriter {
    path: PathBuf,
    out: BufWriter<File>,
}

impl TraceWriter {
    pub fn create(path: &Path) -> Result<Self, TraceError> {
        let io = |source| TraceError::Io {
            path: path.to_path_buf(),
            source,
        };
        // A restarted infer appends to what its predecessor wrote.
        let file = File::options()
            .create(true)
            .append(true)
            .open(path)
            .map_err(io)?;
        Ok(Self {
            path: path.to_path_buf(),
            out: BufWriter::new(file),
        })
    }

    pub fn record(&mut self, row: &TraceRow) -> Result<(), TraceError> {
        let r = (|| {
            write!(
                self.out,
                "{},{},{},{},{},{}",
                row.seq,
                row.frame,
                row.model_version,
                row.model_generation,
                row.latency_ns,
                u8::from(row.swap)
            )?;
            for v in &row.output {
                write!(self.out, ",{v}")?;
            }
            writeln!(self.out)
        })();
        r.map_err(|source| TraceError::Io {
            path: self.path.clone(),
            source,
        })
    }

    pub fn flush(&mut self) -> Result<(), TraceError> {
        self.out.flush().map_err(|source| TraceError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

/// Every complete line of a trace; a last line cut short by a kill is left out.
pub fn read_trace(path: &Path) -> Result<Vec<TraceRow>, TraceError> {
    let io = |source| TraceError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = File::open(path).map_err(io)?;
    let mut rows: Vec<TraceRow> = Vec::new();
    let mut lines = BufReader::new(file).lines().enumerate().peekable();
    while let Some((i, line)) = lines.next() {
        let line = line.map_err(io)?;
        let last = lines.peek().is_none();
        let parsed = parse_row(&line).and_then(|row| match rows.first() {
            Some(first) if first.output.len() != row.output.len() => Err(format!(
                "{} outputs, the first line has {}",
                row.output.len(),
                first.output.len()
            )),
            _ => Ok(row),
        });
        match parsed {
            Ok(row) => rows.push(row),
            Err(_) if last => break,
            Err(message) => {
                return Err(TraceError::Parse {
                    path: path.to_path_buf(),
                    line: i + 1,
                    message,
                });
            }
        }
    }
    Ok(rows)
}

fn parse_row(line: &str) -> Result<TraceRow, String> {
    let mut f = line.split(',');
    let mut int = |name: &str| -> Result<u64, String> {
        f.next()
            .ok_or_else(|| format!("no `{name}`"))?
            .parse::<u64>()
            .map_err(|e| format!("`{name}`: {e}"))
    };
    let seq = int("seq")?;
    let frame = int("frame")? as u32;
    let model_version = int("model_version")?;
    let model_generation = int("model_generation")?;
    let latency_ns = int("latency_ns")?;
    let swap = int("swap")? != 0;
    let output = f
        .map(|v| v.parse::<f32>().map_err(|e| format!("output `{v}`: {e}")))
        .collect::<Result<Vec<_>, _>>()?;
    if output.is_empty() {
        return Err("no outputs".into());
    }
    Ok(TraceRow {
        seq,
        frame,
        model_version,
        model_generation,
        latency_ns,
        swap,
        output,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(seq: u64) -> TraceRow {
        TraceRow {
            seq,
            frame: seq as u32 + 3,
            model_version: 2,
            model_generation: u64::MAX,
            latency_ns: 812_345,
            swap: seq % 2 == 1,
            output: vec![0.25, -1.5e-7, 3.0],
        }
    }

    #[test]
    fn rows_round_trip_and_a_torn_last_line_is_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        let mut w = TraceWriter::create(&path).unwrap();
        for s in 0..3 {
            w.record(&row(s)).unwrap();
        }
        w.flush().unwrap();
        drop(w);
        assert_eq!(read_trace(&path).unwrap(), vec![row(0), row(1), row(2)]);
        // A second incarnation appends; a kill cuts its last line.
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("3,6,2,18446744073709551615,1,1,0.25,-0.");
        std::fs::write(&path, &text).unwrap();
        assert_eq!(read_trace(&path).unwrap().len(), 3);
        text.push_str("\nbad line\n4,7,2,1,1,0,1");
        std::fs::write(&path, &text).unwrap();
        let e = read_trace(&path).unwrap_err().to_string();
        assert!(e.contains("line 4") && e.contains("t.csv"), "{e}");
    }
}
