//! The CPU's level-2 cache size from Linux sysfs, which sizes the pipeline's batches of
//! difference channels ([`super::pipeline`]); not part of the metric (the batch size does not
//! change a bit of the result).

/// The size of CPU 0's level-2 data (or unified) cache from Linux sysfs (`size` is e.g.
/// `1024K`); `None` elsewhere.
pub(super) fn l2_cache_bytes() -> Option<usize> {
    let dir = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    (0..8).find_map(|i| {
        let read = |f: &str| std::fs::read_to_string(dir.join(format!("index{i}/{f}"))).ok();
        let is_l2 = read("level")?.trim() == "2" && read("type")?.trim() != "Instruction";
        is_l2
            .then(|| parse_cache_size(read("size")?.trim()))
            .flatten()
    })
}

/// `1024K`, `2M` or a plain byte count.
fn parse_cache_size(text: &str) -> Option<usize> {
    let (digits, unit) = text.split_at(
        text.find(|c: char| !c.is_ascii_digit())
            .unwrap_or(text.len()),
    );
    let n: usize = digits.parse().ok()?;
    match unit {
        "" => Some(n),
        "K" => n.checked_mul(1 << 10),
        "M" => n.checked_mul(1 << 20),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cache_sizes_parse() {
        assert_eq!(parse_cache_size("1024K"), Some(1 << 20));
        assert_eq!(parse_cache_size("2M"), Some(2 << 20));
        assert_eq!(parse_cache_size("524288"), Some(1 << 19));
        assert_eq!(parse_cache_size("12Q"), None);
        assert_eq!(parse_cache_size("K"), None);
        if let Some(l2) = l2_cache_bytes() {
            assert!((64 << 10..=256 << 20).contains(&l2), "{l2}");
        }
    }
}
