//! Checkpoints: binary and JSON round trips give identical log-probabilities, and every kind
//! of bad file (wrong magic, version, kind, shape, truncated, trailing bytes, non-finite
//! values) is a clear error.

use ope_core::Policy;
use ope_core::seeding::rng_for;
use ope_policies::checkpoint::{self, PolicyKind};
use ope_policies::{
    Error, GaussianMlp, GaussianMlpFile, MlpConfig, SoftmaxTable, SoftmaxTableFile,
};
use rand::RngExt;

fn table() -> SoftmaxTable {
    let mut rng = rng_for(1, &[]);
    let theta = (0..16 * 4).map(|_| rng.random_range(-5.0..5.0)).collect();
    SoftmaxTable::new(16, 4, 1.0, theta).unwrap()
}

fn mlp() -> GaussianMlp {
    let mut rng = rng_for(2, &[]);
    let mut policy = GaussianMlp::new(MlpConfig::new(6, 1), &mut rng).unwrap();
    let mut theta = policy.parameters().to_vec();
    theta
        .iter_mut()
        .for_each(|t| *t += rng.random_range(-0.1..0.1));
    policy.set_parameters(&theta).unwrap();
    policy
}

fn all_table_log_probs(table: &SoftmaxTable) -> Vec<f64> {
    (0..table.n_states())
        .flat_map(|s| (0..table.n_actions()).map(move |a| (s, a)))
        .map(|(s, a)| table.log_prob(&s, &a, &mut ()))
        .collect()
}

fn mlp_log_probs(policy: &GaussianMlp) -> Vec<f64> {
    let mut rng = rng_for(3, &[]);
    let observations: Vec<[f64; 6]> = (0..50)
        .map(|_| [0.0; 6].map(|_| rng.random_range(-2.0..2.0)))
        .collect();
    let actions: Vec<[f64; 1]> = (0..50).map(|_| [rng.random_range(-2.0..2.0)]).collect();
    let mut out = vec![0.0; 50];
    policy.log_prob_batch(
        &observations,
        &actions,
        &mut out,
        &mut ope_policies::MlpWorkspace::default(),
    );
    out
}

fn temp_path(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("ope-policies-tests-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

#[test]
fn softmax_table_round_trips_through_json_and_binary() {
    let original = table();
    let expected = all_table_log_probs(&original);

    let from_json = SoftmaxTable::from_json(&original.to_json()).unwrap();
    assert_eq!(from_json.theta(), original.theta()); // float_roundtrip: the same bits
    assert_eq!(all_table_log_probs(&from_json), expected);

    let from_bytes: SoftmaxTable =
        checkpoint::from_bytes(&checkpoint::to_bytes(&original).unwrap()).unwrap();
    assert_eq!(all_table_log_probs(&from_bytes), expected);

    let json_path = temp_path("table.json");
    original.save_json(&json_path).unwrap();
    assert_eq!(
        all_table_log_probs(&SoftmaxTable::load_json(&json_path).unwrap()),
        expected
    );
    let binary_path = temp_path("table.bin");
    checkpoint::save(&original, &binary_path).unwrap();
    let loaded: SoftmaxTable = checkpoint::load(&binary_path).unwrap();
    assert_eq!(all_table_log_probs(&loaded), expected);
    assert_eq!(loaded, original);
}

#[test]
fn softmax_table_json_has_the_spec_format() {
    let table =
        SoftmaxTable::new(2, 4, 1.0, vec![0.0, 1.0, 2.0, 3.0, -1.0, 0.5, 0.0, 0.0]).unwrap();
    let value: serde_json::Value = serde_json::from_str(&table.to_json()).unwrap();
    let expected = serde_json::json!({
        "kind": "softmax-table",
        "n_states": 2,
        "n_actions": 4,
        "temperature": 1.0,
        "theta": [[0.0, 1.0, 2.0, 3.0], [-1.0, 0.5, 0.0, 0.0]],
    });
    assert_eq!(value, expected);
    // A hand-written file in that format reads back.
    let written = r#"{"kind": "softmax-table", "n_states": 1, "n_actions": 2,
                      "temperature": 0.5, "theta": [[1, -1]]}"#;
    let read = SoftmaxTable::from_json(written).unwrap();
    assert_eq!((read.temperature(), read.theta()), (0.5, &[1.0, -1.0][..]));
}

#[test]
fn gaussian_mlp_round_trips_through_binary_and_json() {
    let original = mlp();
    let expected = mlp_log_probs(&original);
    let bytes = checkpoint::to_bytes(&original).unwrap();
    // Compact: the 24-byte header, 1 314 parameters of 8 bytes, a few bytes of configuration.
    assert!(
        bytes.len() < 24 + 8 * original.n_parameters() + 64,
        "{} bytes",
        bytes.len()
    );
    let from_bytes: GaussianMlp = checkpoint::from_bytes(&bytes).unwrap();
    assert_eq!(from_bytes, original);
    assert_eq!(mlp_log_probs(&from_bytes), expected);
    let from_json: GaussianMlp =
        serde_json::from_str(&serde_json::to_string(&original).unwrap()).unwrap();
    assert_eq!(mlp_log_probs(&from_json), expected);
    let path = temp_path("mlp.bin");
    checkpoint::save(&original, &path).unwrap();
    assert_eq!(
        mlp_log_probs(&checkpoint::load::<GaussianMlp>(&path).unwrap()),
        expected
    );
    assert_eq!(
        checkpoint::peek_kind(&bytes).unwrap(),
        PolicyKind::GaussianMlp
    );
}

#[test]
fn wrong_kind_is_an_error() {
    let bytes = checkpoint::to_bytes(&table()).unwrap();
    let error = checkpoint::from_bytes::<GaussianMlp>(&bytes).unwrap_err();
    assert!(
        matches!(&error, Error::WrongKind { expected: "gaussian-mlp", found } if found == "softmax-table"),
        "{error}"
    );
    let json = serde_json::to_string(&mlp()).unwrap();
    assert!(matches!(
        SoftmaxTable::from_json(&json),
        Err(Error::Json(_))
    ));
    let relabelled = table().to_json().replace("softmax-table", "gaussian-mlp");
    assert!(matches!(
        SoftmaxTable::from_json(&relabelled),
        Err(Error::WrongKind { .. })
    ));
}

#[test]
fn wrong_magic_and_version_are_errors() {
    let mut bytes = checkpoint::to_bytes(&table()).unwrap();
    let mut bad_magic = bytes.clone();
    bad_magic[0] = b'X';
    assert!(matches!(
        checkpoint::from_bytes::<SoftmaxTable>(&bad_magic),
        Err(Error::NotACheckpoint { .. })
    ));
    assert!(matches!(
        checkpoint::from_bytes::<SoftmaxTable>(b"{\"kind\": \"softmax-table\"}"),
        Err(Error::NotACheckpoint { .. })
    ));
    bytes[8] = 3; // format version 3
    let error = checkpoint::from_bytes::<SoftmaxTable>(&bytes).unwrap_err();
    assert!(
        matches!(
            error,
            Error::UnsupportedVersion {
                found: 3,
                supported: 2
            }
        ),
        "{error}"
    );
    assert!(error.to_string().contains("version 3"));
}

/// The version-1 form of a version-2 checkpoint: the same header without the checksum.
fn as_version_1(bytes: &[u8]) -> Vec<u8> {
    let mut old = bytes[..20].to_vec();
    old[8..10].copy_from_slice(&1u16.to_le_bytes());
    old.extend_from_slice(&bytes[checkpoint::HEADER_LEN..]);
    old
}

/// The offset in a Gaussian-MLP checkpoint of the number of hidden layers: the payload starts
/// with the kind string and then the configuration's observation_dim, action_dim and
/// hidden_sizes, each a one-byte varint here.
fn hidden_count_offset(bytes: &[u8]) -> usize {
    let kind = bytes
        .windows(12)
        .position(|w| w == b"gaussian-mlp")
        .expect("the kind string is in the payload");
    let offset = kind + 12 + 2;
    assert_eq!(bytes[offset], 2, "two hidden layers");
    offset
}

#[test]
fn version_1_files_are_still_read() {
    for bytes in [
        checkpoint::to_bytes(&table()).unwrap(),
        checkpoint::to_bytes(&mlp()).unwrap(),
    ] {
        let old = as_version_1(&bytes);
        assert_eq!(old.len(), bytes.len() - 4);
        if checkpoint::peek_kind(&old).unwrap() == PolicyKind::SoftmaxTable {
            assert_eq!(
                checkpoint::from_bytes::<SoftmaxTable>(&old).unwrap(),
                table()
            );
        } else {
            assert_eq!(checkpoint::from_bytes::<GaussianMlp>(&old).unwrap(), mlp());
        }
    }
    // Version 1 has no checksum: a damaged count of hidden layers is caught by the decoder,
    // with a message that says what failed.
    let mut old = as_version_1(&checkpoint::to_bytes(&mlp()).unwrap());
    let offset = hidden_count_offset(&old);
    old[offset] = 0;
    let error = checkpoint::from_bytes::<GaussianMlp>(&old).unwrap_err();
    assert!(matches!(error, Error::Payload { .. }), "{error}");
    assert!(
        error.to_string().starts_with(
            "corrupt checkpoint payload: the payload does not decode as a gaussian-mlp policy"
        ),
        "{error}"
    );
}

#[test]
fn the_checksum_catches_every_changed_byte() {
    let bytes = checkpoint::to_bytes(&SoftmaxTable::new(2, 3, 1.0, vec![0.1; 6]).unwrap()).unwrap();
    for i in 0..bytes.len() {
        for flip in [0x01, 0x80, 0xff] {
            let mut changed = bytes.clone();
            changed[i] ^= flip;
            assert!(
                checkpoint::from_bytes::<SoftmaxTable>(&changed).is_err(),
                "byte {i} ^ {flip:#x} gave a policy"
            );
        }
    }
    // Eight garbage bytes in the weights: a checksum error, not a different policy.
    let policy = mlp();
    let mut bytes = checkpoint::to_bytes(&policy).unwrap();
    let middle = bytes.len() / 2;
    bytes[middle..middle + 8].copy_from_slice(b"garbage!");
    let error = checkpoint::from_bytes::<GaussianMlp>(&bytes).unwrap_err();
    assert!(
        error.to_string().starts_with(
            "corrupt checkpoint payload: checksum mismatch (the header records CRC-32 0x"
        ),
        "{error}"
    );
    // A hidden-layer count edited to 0: the checksum again.
    let mut bytes = checkpoint::to_bytes(&policy).unwrap();
    let offset = hidden_count_offset(&bytes);
    bytes[offset] = 0;
    let error = checkpoint::from_bytes::<GaussianMlp>(&bytes).unwrap_err();
    assert!(error.to_string().contains("checksum mismatch"), "{error}");
    // The checksum matches the CRC-32 of header and payload, computed here bit by bit.
    let bytes = checkpoint::to_bytes(&policy).unwrap();
    let mut covered = bytes[..20].to_vec();
    covered.extend_from_slice(&bytes[24..]);
    let recorded = u32::from_le_bytes(bytes[20..24].try_into().unwrap());
    assert_eq!(recorded, crc32_bitwise(&covered));
}

/// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320), one bit at a time.
fn crc32_bitwise(bytes: &[u8]) -> u32 {
    let mut crc = !0u32;
    for &byte in bytes {
        crc ^= u32::from(byte);
        for _ in 0..8 {
            crc = if crc & 1 == 1 {
                (crc >> 1) ^ 0xEDB8_8320
            } else {
                crc >> 1
            };
        }
    }
    !crc
}

#[test]
fn a_valid_file_with_an_empty_hidden_layer_says_so() {
    let mut file = GaussianMlpFile::from(mlp());
    file.config.hidden_sizes[0] = 0;
    let error =
        checkpoint::from_bytes::<GaussianMlp>(&checkpoint::to_bytes(&file).unwrap()).unwrap_err();
    assert!(
        error.to_string().contains("hidden layer 0 has width 0"),
        "{error}"
    );
}

#[test]
fn empty_short_and_endless_files_are_errors() {
    let error = checkpoint::from_bytes::<GaussianMlp>(b"").unwrap_err();
    assert_eq!(
        error.to_string(),
        "truncated checkpoint: expected 24 bytes, found 0"
    );
    let error = checkpoint::from_bytes::<GaussianMlp>(b"BPSPO").unwrap_err();
    assert_eq!(
        error.to_string(),
        "truncated checkpoint: expected 24 bytes, found 5"
    );
    let error = checkpoint::from_bytes::<GaussianMlp>(b"hello").unwrap_err();
    assert!(matches!(error, Error::NotACheckpoint { .. }), "{error}");
    // `/dev/zero` ends at the size limit instead of filling the memory.
    let zero = std::path::Path::new("/dev/zero");
    if zero.exists() {
        let error = checkpoint::load::<GaussianMlp>(zero).unwrap_err();
        assert_eq!(
            error.to_string(),
            format!(
                "cannot read /dev/zero: larger than the limit of {} bytes for a policy file",
                checkpoint::MAX_FILE_BYTES
            )
        );
    }
}

/// Every proper prefix of a checkpoint is an error, never a panic or a policy.
#[test]
fn truncated_files_are_errors() {
    for bytes in [
        checkpoint::to_bytes(&SoftmaxTable::new(2, 3, 1.0, vec![0.1; 6]).unwrap()).unwrap(),
        checkpoint::to_bytes(&mlp()).unwrap(),
    ] {
        for len in 0..bytes.len() {
            let error = checkpoint::from_bytes::<SoftmaxTable>(&bytes[..len])
                .err()
                .and(checkpoint::from_bytes::<GaussianMlp>(&bytes[..len]).err())
                .unwrap_or_else(|| panic!("a {len}-byte prefix decoded"));
            assert!(
                matches!(
                    error,
                    Error::Truncated { .. } | Error::NotACheckpoint { .. }
                ),
                "prefix of {len} bytes: {error}"
            );
        }
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(checkpoint::from_bytes::<GaussianMlp>(&longer).is_err());
        assert!(checkpoint::from_bytes::<SoftmaxTable>(&longer).is_err());
    }
    let error =
        checkpoint::from_bytes::<GaussianMlp>(&checkpoint::to_bytes(&mlp()).unwrap()[..100])
            .unwrap_err();
    assert!(error.to_string().contains("truncated"), "{error}");
}

#[test]
fn wrong_shapes_are_errors() {
    // Binary: a table file whose rows do not match n_states, and one with a short row.
    let mut file = table().to_file();
    file.n_states = 17;
    let bytes = checkpoint::to_bytes(&file).unwrap();
    let error = checkpoint::from_bytes::<SoftmaxTable>(&bytes).unwrap_err();
    assert!(matches!(error, Error::Payload { .. }), "{error}");
    assert!(
        error
            .to_string()
            .contains("n_states is 17 but theta has 16 rows"),
        "{error}"
    );
    let mut file = table().to_file();
    file.theta[3].pop();
    let error =
        checkpoint::from_bytes::<SoftmaxTable>(&checkpoint::to_bytes(&file).unwrap()).unwrap_err();
    assert!(
        error.to_string().contains("row 3 of theta has 3 entries"),
        "{error}"
    );
    // An MLP file with one parameter too few for its configuration.
    let mut file = GaussianMlpFile::from(mlp());
    file.parameters.pop();
    let error =
        checkpoint::from_bytes::<GaussianMlp>(&checkpoint::to_bytes(&file).unwrap()).unwrap_err();
    assert!(
        error
            .to_string()
            .contains("expected length 1314, found 1313"),
        "{error}"
    );
    // JSON with the same faults.
    let mut file = table().to_file();
    file.theta.pop();
    let json = serde_json::to_string(&file).unwrap();
    let error = SoftmaxTable::from_json(&json).unwrap_err();
    assert!(matches!(error, Error::InvalidPolicy { .. }), "{error}");
    // A valid file of another environment's shape is caught by the shape check.
    let error = table().check_shape(100, 4).unwrap_err();
    assert!(
        error
            .to_string()
            .contains("expected 100 states × 4 actions, the table has 16 × 4")
    );
}

#[test]
fn bad_values_in_files_are_errors() {
    let mut file: SoftmaxTableFile = table().to_file();
    file.temperature = -1.0;
    let error = SoftmaxTable::from_json(&serde_json::to_string(&file).unwrap()).unwrap_err();
    assert!(
        error
            .to_string()
            .contains("temperature must be finite and positive"),
        "{error}"
    );
    let mut file = table().to_file();
    file.theta[2][1] = f64::INFINITY;
    let error =
        checkpoint::from_bytes::<SoftmaxTable>(&checkpoint::to_bytes(&file).unwrap()).unwrap_err();
    assert!(
        error
            .to_string()
            .contains("theta[state 2][action 1] is not finite"),
        "{error}"
    );
    let unknown_field = r#"{"kind": "softmax-table", "n_states": 1, "n_actions": 1,
                            "temperature": 1.0, "theta": [[0]], "extra": 1}"#;
    assert!(matches!(
        SoftmaxTable::from_json(unknown_field),
        Err(Error::Json(_))
    ));
    let missing = std::path::Path::new("/nonexistent/policy.json");
    let error = SoftmaxTable::load_json(missing).unwrap_err();
    assert!(
        error.to_string().contains("/nonexistent/policy.json"),
        "{error}"
    );
}

/// The documented example, byte for byte: the table θ = [[0.5, −0.25]] (one state, two
/// actions, τ = 1). The checksum was computed apart from this crate, with Python's
/// `zlib.crc32` over the first 20 bytes and the payload.
#[test]
fn the_checkpoint_of_a_small_table_has_the_documented_bytes() {
    let dump = "
        42 50 53 50 4f 4c 43 59  02 00  01 00  2a 00 00 00 00 00 00 00  8d ab a7 5e
        0d 73 6f 66 74 6d 61 78 2d 74 61 62 6c 65  01  02  00 00 00 00 00 00 f0 3f
        01 02  00 00 00 00 00 00 e0 3f  00 00 00 00 00 00 d0 bf";
    let expected: Vec<u8> = dump
        .split_whitespace()
        .map(|pair| u8::from_str_radix(pair, 16).unwrap())
        .collect();
    assert_eq!(expected.len(), 66);
    let table = SoftmaxTable::new(1, 2, 1.0, vec![0.5, -0.25]).unwrap();
    assert_eq!(checkpoint::to_bytes(&table).unwrap(), expected);
    assert_eq!(
        checkpoint::from_bytes::<SoftmaxTable>(&expected).unwrap(),
        table
    );
}
