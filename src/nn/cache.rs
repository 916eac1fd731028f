//! A content-keyed store on disk for derived data that is slow to make and exactly repeatable:
//! the frozen backbone's pooled features of a batch of views, and rendered camera view sets.
//!
//! Off unless `PILOTAGE_CACHE` names a folder ([`Cache::from_env`]). Each entry is one file named
//! by its 128-bit key, the hash of everything its value is a function of (the inputs' bytes, the
//! weights' bytes, the thread count, [`FORMAT`]); a hit returns the bytes that the computation
//! wrote, so a run that reads the cache gives the same answer, bit for bit, as one that does
//! not (tests/it/cache.rs). Writes go through a temporary name and a rename, so concurrent
//! processes may share a folder. An entry that cannot be read, or whose header, length or
//! checksum is wrong, is a miss: it is computed again and written over. A folder that cannot
//! be written makes every lookup a miss, with one warning on stderr.
//!
//! The key covers data, not code: a folder is meant for one build of pilotage (the test suite
//! makes a fresh one per run); after changing the code that makes an entry, empty it.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

/// The entries' layout version: part of every key, so entries of another layout never match.
pub const FORMAT: u32 = 1;

const MAGIC: &[u8; 8] = b"PLTCACHE";

/// An open cache folder.
#[derive(Debug, Clone)]
pub struct Cache {
    dir: PathBuf,
}

static WARNED: AtomicBool = AtomicBool::new(false);

impl Cache {
    /// The folder `PILOTAGE_CACHE` names, or none (no caching) when it is unset or empty.
    pub fn from_env() -> Option<Cache> {
        let d = std::env::var_os("PILOTAGE_CACHE")?;
        (!d.is_empty()).then(|| Cache { dir: PathBuf::from(d) })
    }

    pub fn at(dir: impl Into<PathBuf>) -> Cache {
        Cache { dir: dir.into() }
    }

    fn path(&self, kind: &str, key: Key) -> PathBuf {
        self.dir.join(kind).join(format!("{:016x}{:016x}", key.0, key.1))
    }

    /// The value stored under `key`, if a whole, intact entry is there.
    pub fn get(&self, kind: &str, key: Key) -> Option<Vec<u8>> {
        let bytes = std::fs::read(self.path(kind, key)).ok()?;
        let head = MAGIC.len() + 4 + 16 + 8;
        if bytes.len() < head + 16 || &bytes[..8] != MAGIC {
            return None;
        }
        let word = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().unwrap());
        let format = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
        let (k0, k1, len) = (word(12), word(20), word(28) as usize);
        if format != FORMAT || (k0, k1) != (key.0, key.1) || bytes.len() != head + len + 16 {
            return None;
        }
        let payload = &bytes[head..head + len];
        let sum = Key::of(&[payload]);
        (sum.0 == word(head + len) && sum.1 == word(head + len + 8)).then(|| payload.to_vec())
    }

    /// Stores `value` under `key` (through a temporary file, then a rename). A failure to
    /// write is reported once per process and otherwise ignored: the cache only saves time.
    pub fn put(&self, kind: &str, key: Key, value: &[u8]) {
        let path = self.path(kind, key);
        let write = || -> std::io::Result<()> {
            std::fs::create_dir_all(path.parent().unwrap())?;
            let mut bytes = Vec::with_capacity(value.len() + 52);
            bytes.extend_from_slice(MAGIC);
            bytes.extend_from_slice(&FORMAT.to_le_bytes());
            for w in [key.0, key.1, value.len() as u64] {
                bytes.extend_from_slice(&w.to_le_bytes());
            }
            bytes.extend_from_slice(value);
            let sum = Key::of(&[value]);
            bytes.extend_from_slice(&sum.0.to_le_bytes());
            bytes.extend_from_slice(&sum.1.to_le_bytes());
            let tmp = path.with_extension(format!("tmp{}", std::process::id()));
            std::fs::write(&tmp, &bytes)?;
            std::fs::rename(&tmp, &path)
        };
        if let Err(e) = write()
            && !WARNED.swap(true, Ordering::Relaxed)
        {
            eprintln!("pilotage: cache folder {}: {e} (running without the cache)", self.dir.display());
        }
    }
}

/// A 128-bit content key: two independent 64-bit multiply–rotate hashes of the same words.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Key(pub u64, pub u64);

impl Key {
    /// The key of `parts`, each hashed with its length, in order.
    pub fn of(parts: &[&[u8]]) -> Key {
        let mut h = Hasher::new();
        for p in parts {
            h.bytes(p);
        }
        h.finish()
    }
}

/// The incremental form of [`Key::of`].
#[derive(Debug, Clone)]
pub struct Hasher {
    a: u64,
    b: u64,
}

impl Default for Hasher {
    fn default() -> Self {
        Self::new()
    }
}

impl Hasher {
    pub fn new() -> Self {
        Hasher { a: 0x243f_6a88_85a3_08d3 ^ FORMAT as u64, b: 0x1319_8a2e_0370_7344 }
    }

    fn word(&mut self, w: u64) {
        self.a = (self.a ^ w).wrapping_mul(0x9e37_79b9_7f4a_7c15).rotate_left(29);
        self.b = (self.b ^ w.rotate_left(32)).wrapping_mul(0xc2b2_ae3d_27d4_eb4f).rotate_left(31);
    }

    /// Adds `bytes` and their length.
    pub fn bytes(&mut self, bytes: &[u8]) {
        self.word(bytes.len() as u64);
        let mut chunks = bytes.chunks_exact(8);
        for c in &mut chunks {
            self.word(u64::from_le_bytes(c.try_into().unwrap()));
        }
        let rest = chunks.remainder();
        if !rest.is_empty() {
            let mut last = [0u8; 8];
            last[..rest.len()].copy_from_slice(rest);
            self.word(u64::from_le_bytes(last));
        }
    }

    pub fn u64(&mut self, v: u64) {
        self.word(v);
    }

    pub fn f64(&mut self, v: f64) {
        self.word(v.to_bits());
    }

    pub fn finish(&self) -> Key {
        let fold = |x: u64| {
            let x = (x ^ (x >> 33)).wrapping_mul(0xff51_afd7_ed55_8ccd);
            let x = (x ^ (x >> 33)).wrapping_mul(0xc4ce_b9fe_1a85_ec53);
            x ^ (x >> 33)
        };
        Key(fold(self.a), fold(self.b ^ self.a.rotate_left(17)))
    }
}

/// The key of a map's content: its name, bounds and resolution, and every file under
/// [`MapSource::files`](crate::map::MapSource::files) with its size and modification time.
/// `None` for a source without files, or one whose files cannot be listed.
pub fn map_key(map: &dyn crate::map::MapSource) -> Option<Key> {
    fn walk(dir: &std::path::Path, base: &std::path::Path, h: &mut Hasher) -> std::io::Result<()> {
        let meta = std::fs::metadata(dir)?;
        if meta.is_file() {
            h.bytes(dir.strip_prefix(base).unwrap_or(dir).as_os_str().as_encoded_bytes());
            h.u64(meta.len());
            let t = meta.modified()?.duration_since(std::time::UNIX_EPOCH).unwrap_or_default();
            h.u64(t.as_nanos() as u64);
            return Ok(());
        }
        let mut entries: Vec<_> =
            std::fs::read_dir(dir)?.map(|e| e.map(|e| e.path())).collect::<Result<_, _>>()?;
        entries.sort();
        for e in entries {
            walk(&e, base, h)?;
        }
        Ok(())
    }
    let root = map.files()?;
    let mut h = Hasher::new();
    h.bytes(map.name().as_bytes());
    let b = map.bounds();
    for v in [b.south, b.north, b.west, b.east, map.native_resolution()] {
        h.f64(v);
    }
    walk(&root, &root, &mut h).ok()?;
    Some(h.finish())
}

/// A little-endian byte encoder for cache entries.
#[derive(Default)]
pub struct Writer(pub Vec<u8>);

impl Writer {
    pub fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.u64(v.to_bits());
    }
    pub fn bytes(&mut self, b: &[u8]) {
        self.u64(b.len() as u64);
        self.0.extend_from_slice(b);
    }
    pub fn f32s(&mut self, v: &[f32]) {
        self.u64(v.len() as u64);
        self.0.extend(v.iter().flat_map(|x| x.to_le_bytes()));
    }
}

/// The decoder of [`Writer`]'s bytes: every read is `None` past the end.
pub struct Reader<'a>(pub &'a [u8]);

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Option<&[u8]> {
        (self.0.len() >= n).then(|| {
            let (a, b) = self.0.split_at(n);
            self.0 = b;
            a
        })
    }
    pub fn u64(&mut self) -> Option<u64> {
        Some(u64::from_le_bytes(self.take(8)?.try_into().ok()?))
    }
    pub fn f64(&mut self) -> Option<f64> {
        Some(f64::from_bits(self.u64()?))
    }
    pub fn bytes(&mut self) -> Option<Vec<u8>> {
        let n = usize::try_from(self.u64()?).ok()?;
        Some(self.take(n)?.to_vec())
    }
    pub fn f32s(&mut self) -> Option<Vec<f32>> {
        let n = usize::try_from(self.u64()?).ok()?;
        f32_values(self.take(n.checked_mul(4)?)?)
    }
    /// Whether every byte was read.
    pub fn done(&self) -> bool {
        self.0.is_empty()
    }
}

/// The key of the variables of `vs` that `pick` names: each name, shape and value, in name order.
pub fn weights_key(vs: &tch::nn::VarStore, pick: impl Fn(&str) -> bool) -> Key {
    let mut vars: Vec<(String, tch::Tensor)> = vs.variables().into_iter().filter(|(n, _)| pick(n)).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut h = Hasher::new();
    for (name, t) in &vars {
        h.bytes(name.as_bytes());
        h.bytes(&tensor_bytes(t));
    }
    h.finish()
}

/// The shape and f32 values of `t`, as bytes.
fn tensor_bytes(t: &tch::Tensor) -> Vec<u8> {
    let mut b: Vec<u8> = t.size().iter().flat_map(|d| d.to_le_bytes()).collect();
    let v = Vec::<f32>::try_from(t.to_kind(tch::Kind::Float).to_device(tch::Device::Cpu).flatten(0, -1))
        .unwrap_or_default();
    b.extend(f32_bytes(&v));
    b
}

/// `compute()`, a float tensor [N, C] that is a function of the inputs `x` and the weights of
/// key `weights` alone, read from the cache under `kind` where it was stored before (and
/// stored there otherwise). The key also holds libtorch's thread count, which may change the
/// last bits of a float32 reduction.
pub fn rows(
    cache: &Cache,
    kind: &str,
    weights: Key,
    x: &tch::Tensor,
    compute: impl FnOnce() -> tch::Tensor,
) -> tch::Tensor {
    let mut h = Hasher::new();
    h.bytes(kind.as_bytes());
    h.u64(weights.0);
    h.u64(weights.1);
    h.u64(tch::get_num_threads() as u64);
    h.bytes(&tensor_bytes(x));
    let key = h.finish();
    if let Some(b) = cache.get(kind, key).filter(|b| b.len() >= 16) {
        let n = i64::from_le_bytes(b[..8].try_into().unwrap());
        let c = i64::from_le_bytes(b[8..16].try_into().unwrap());
        if let Some(v) = f32_values(&b[16..]).filter(|v| n >= 0 && c >= 0 && v.len() as i64 == n * c) {
            return tch::Tensor::from_slice(&v).reshape([n, c]).to_device(x.device());
        }
    }
    let y = compute();
    if let [n, c] = y.size()[..] {
        let v = Vec::<f32>::try_from(y.to_kind(tch::Kind::Float).to_device(tch::Device::Cpu).flatten(0, -1));
        if let (Ok(v), tch::Kind::Float) = (v, y.kind()) {
            let mut b = Vec::with_capacity(16 + 4 * v.len());
            b.extend_from_slice(&n.to_le_bytes());
            b.extend_from_slice(&c.to_le_bytes());
            b.extend(f32_bytes(&v));
            cache.put(kind, key, &b);
        }
    }
    y
}

/// The bytes of f32 values, little-endian.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// f32 values from their little-endian bytes (`None` when the length is not a multiple of 4).
pub fn f32_values(b: &[u8]) -> Option<Vec<f32>> {
    b.len()
        .is_multiple_of(4)
        .then(|| b.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("pilotage-cache-unit-{}-{name}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        d
    }

    #[test]
    fn an_entry_reads_back_and_a_damaged_one_is_a_miss() {
        let d = dir("entry");
        let c = Cache::at(&d);
        let k = Key::of(&[b"views", &[1, 2, 3]]);
        assert_eq!(c.get("x", k), None);
        c.put("x", k, b"payload");
        assert_eq!(c.get("x", k).as_deref(), Some(&b"payload"[..]));
        // Another key, a flipped payload byte, a cut file: misses.
        assert_eq!(c.get("x", Key::of(&[b"views", &[1, 2, 4]])), None);
        let p = c.path("x", k);
        let mut bytes = std::fs::read(&p).unwrap();
        let i = bytes.len() - 20;
        bytes[i] ^= 1;
        std::fs::write(&p, &bytes).unwrap();
        assert_eq!(c.get("x", k), None);
        std::fs::write(&p, &bytes[..bytes.len() - 3]).unwrap();
        assert_eq!(c.get("x", k), None);
        // Written over, it reads again.
        c.put("x", k, b"payload");
        assert_eq!(c.get("x", k).as_deref(), Some(&b"payload"[..]));
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn keys_separate_parts_and_lengths() {
        assert_ne!(Key::of(&[b"ab", b"c"]), Key::of(&[b"a", b"bc"]));
        assert_ne!(Key::of(&[b"a"]), Key::of(&[b"a\0"]));
        assert_ne!(Key::of(&[&[0u8; 8]]), Key::of(&[&[0u8; 16]]));
        assert_eq!(Key::of(&[b"same"]), Key::of(&[b"same"]));
    }

    #[test]
    fn an_unwritable_folder_is_a_miss_not_an_error() {
        let d = dir("file");
        std::fs::write(&d, b"not a folder").unwrap();
        let c = Cache::at(&d);
        let k = Key::of(&[b"k"]);
        c.put("x", k, b"v");
        assert_eq!(c.get("x", k), None);
        std::fs::remove_file(&d).ok();
    }
}
