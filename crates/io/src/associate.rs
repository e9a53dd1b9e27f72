//! Association of two timestamp lists, as TUM's `associate.py` does it.

/// Pairs timestamps of `first` and `second` one-to-one: among all pairs closer than `max_difference` seconds
/// (strictly), the closest pairs are taken first, each timestamp at most once. Returns index pairs sorted by
/// `first`. This is TUM's `associate.py` rule; both inputs must be sorted ascending.
pub fn associate(first: &[f64], second: &[f64], max_difference: f64) -> Vec<(usize, usize)> {
    // Candidate pairs in a sliding window, so the cost is linear in the list lengths for realistic rates.
    let mut candidates = Vec::new();
    let mut start = 0;
    for (i, &a) in first.iter().enumerate() {
        while start < second.len() && second[start] <= a - max_difference {
            start += 1;
        }
        for (j, &b) in second.iter().enumerate().skip(start) {
            if b >= a + max_difference {
                break;
            }
            candidates.push(((a - b).abs(), i, j));
        }
    }
    // Ties broken by the timestamps themselves, as Python's tuple sort in associate.py does.
    candidates.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)).then(x.2.cmp(&y.2)));
    let mut used_first = vec![false; first.len()];
    let mut used_second = vec![false; second.len()];
    let mut matches = Vec::new();
    for (_, i, j) in candidates {
        if !used_first[i] && !used_second[j] {
            used_first[i] = true;
            used_second[j] = true;
            matches.push((i, j));
        }
    }
    matches.sort_unstable();
    matches
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn closest_pairs_win_and_each_stamp_is_used_once() {
        let rgb = [0.0, 0.033, 0.066, 0.5];
        let depth = [0.001, 0.03, 0.045, 0.9];
        // 0.0-0.001, 0.033-0.03 (0.003), 0.066-0.045 (0.021 >= 0.02: no), 0.5: nothing near.
        assert_eq!(associate(&rgb, &depth, 0.02), vec![(0, 0), (1, 1)]);
        // One depth stamp between two colour stamps goes to the closer one only.
        assert_eq!(associate(&[1.0, 1.012], &[1.007], 0.02), vec![(1, 0)]);
    }
}
