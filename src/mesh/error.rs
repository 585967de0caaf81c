//! The one error type of the mesh module.
//!
//! Every variant names the file (or the upload, or the built-in), the element
//! (vertex, triangle, line, accessor) and the rule that was broken, so that the
//! message can be shown to whoever sent the mesh. Bytes from the network are
//! untrusted: every reader returns one of these instead of panicking.

/// What went wrong while reading, building or validating a mesh.
#[derive(Debug, thiserror::Error)]
pub enum MeshError {
    /// The file could not be read from disk.
    #[error("mesh file {file}: {source}")]
    Io {
        /// The path, as given.
        file: String,
        /// The operating system's error.
        #[source]
        source: std::io::Error,
    },

    /// The bytes are not a file of the format they claim (or were detected) to be.
    #[error("mesh {file}: malformed {format} data: {detail}")]
    Malformed {
        /// The file name or upload label.
        file: String,
        /// The format being read ("OBJ", "PLY", "glTF").
        format: &'static str,
        /// What the reader found, in words.
        detail: String,
    },

    /// The file ends before the data its header announces.
    #[error("mesh {file}: truncated {format} data: {detail}")]
    Truncated {
        /// The file name or upload label.
        file: String,
        /// The format being read.
        format: &'static str,
        /// What was expected and what was found.
        detail: String,
    },

    /// A well-formed file uses a feature this importer does not read.
    #[error("mesh {file}: unsupported {format} content: {detail}")]
    Unsupported {
        /// The file name or upload label.
        file: String,
        /// The format being read.
        format: &'static str,
        /// The feature, and what is supported instead.
        detail: String,
    },

    /// After dropping degenerate triangles nothing is left to render.
    #[error("mesh {file} has no triangles{detail}")]
    NoTriangles {
        /// The file name or upload label.
        file: String,
        /// Why (for example how many degenerate triangles were dropped), starting with ": ", or empty.
        detail: String,
    },

    /// A face refers to a vertex that does not exist.
    #[error("mesh {file}: {location} refers to vertex {index}, but there are only {vertex_count} vertices")]
    IndexOutOfRange {
        /// The file name or upload label.
        file: String,
        /// Where: "triangle 12", "OBJ line 40", "PLY face 7", "glTF mesh 0 primitive 1".
        location: String,
        /// The offending index (0-based; for OBJ as written in the file, 1-based or negative).
        index: i64,
        /// How many vertices (of that kind) there are.
        vertex_count: usize,
    },

    /// A position, normal or texture coordinate is NaN or infinite.
    #[error("mesh {file}: vertex {vertex} has a non-finite {attribute} {value}: every value must be finite")]
    NonFinite {
        /// The file name or upload label.
        file: String,
        /// The vertex index (0-based, in the imported mesh).
        vertex: usize,
        /// "position", "normal", "texture coordinate" or "tangent".
        attribute: &'static str,
        /// The offending value, printed.
        value: String,
    },

    /// More vertices or triangles than the configured limit.
    #[error("mesh {file} has {count} {what}: more than the limit of {limit}")]
    TooLarge {
        /// The file name or upload label.
        file: String,
        /// "vertices" or "triangles".
        what: &'static str,
        /// How many the file declares or holds.
        count: u64,
        /// The limit ([`super::ImportOptions`]).
        limit: u64,
    },

    /// The bounding box is absurdly large or small (mm).
    #[error("mesh {file}: {detail}")]
    BadExtent {
        /// The file name or upload label.
        file: String,
        /// The measured extent and the rule, in words.
        detail: String,
    },

    /// An import option or a built-in's parameter is not allowed.
    #[error("mesh option {name} = {value} is not allowed: {rule}")]
    InvalidOption {
        /// The option or parameter name.
        name: &'static str,
        /// Its value, printed.
        value: String,
        /// The rule it breaks.
        rule: &'static str,
    },

    /// A finished [`super::Mesh`] breaks one of its invariants ([`super::Mesh::validate`]).
    #[error("mesh {file} is invalid: {element} breaks the rule: {rule}")]
    Invalid {
        /// The file name or label.
        file: String,
        /// The element: "vertex 3", "triangle 7", "arrays".
        element: String,
        /// The rule, in words.
        rule: String,
    },
}

/// Cuts a third-party parser's message to a length fit for an error line.
pub(crate) fn clip(message: impl std::fmt::Display) -> String {
    const MAX: usize = 300;
    let s = message.to_string().replace(['\n', '\t'], " ");
    if s.chars().count() <= MAX {
        s
    } else {
        let mut out: String = s.chars().take(MAX).collect();
        out.push_str("...");
        out
    }
}
