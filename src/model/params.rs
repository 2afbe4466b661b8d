//! One flat parameter vector with a named layout (name -> offset, shape).
use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ParamEntry {
    pub name: String,
    pub offset: usize,
    pub shape: Vec<usize>,
}

impl ParamEntry {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Layout {
    pub entries: Vec<ParamEntry>,
    pub len: usize,
}

impl Layout {
    /// Append a block and return its offset.
    pub fn push(&mut self, name: impl Into<String>, shape: &[usize]) -> usize {
        let off = self.len;
        let e = ParamEntry {
            name: name.into(),
            offset: off,
            shape: shape.to_vec(),
        };
        self.len += e.len();
        self.entries.push(e);
        off
    }
    pub fn get(&self, name: &str) -> Option<&ParamEntry> {
        self.entries.iter().find(|e| e.name == name)
    }
    /// The name of the entry that holds flat index `i` (for error messages).
    pub fn name_of(&self, i: usize) -> String {
        for e in &self.entries {
            if i >= e.offset && i < e.offset + e.len() {
                return format!("{}[{}]", e.name, i - e.offset);
            }
        }
        format!("#{i}")
    }
}
