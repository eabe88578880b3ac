use super::*;

/// A random-dot pair with a known constant disparity.
fn shifted_pair(w: u32, h: u32, shift: usize) -> (GrayImage, GrayImage) {
    let mut seed = 12345u32;
    let mut rnd = || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        (seed >> 16) as u16
    };
    let wide = w as usize + shift;
    let base: Vec<u16> = (0..wide * h as usize).map(|_| rnd()).collect();
    let mut l = Vec::new();
    let mut r = Vec::new();
    for y in 0..h as usize {
        for x in 0..w as usize {
            l.push(base[y * wide + x]);
            // left x sees scene point x; right sees it at x - shift.
            r.push(base[y * wide + x + shift]);
        }
    }
    (
        GrayImage::from_vec(w, h, l).expect("size"),
        GrayImage::from_vec(w, h, r).expect("size"),
    )
}

#[test]
fn recovers_constant_shift() -> Result<(), StereoError> {
    let (l, r) = shifted_pair(160, 60, 9);
    let mut m = StereoMatcher::new(
        160,
        60,
        StereoConfig {
            max_disparity: 32,
            ..Default::default()
        },
    )?;
    let disp = m.disparity_from_stereo(&l, &r)?;
    let mut good = 0;
    let mut valid = 0;
    for v in 0..60 {
        for u in 40..160 {
            if let Some(d) = disp.get(u, v) {
                valid += 1;
                if (d - 9.0).abs() < 0.5 {
                    good += 1;
                }
            }
        }
    }
    assert!(valid > 120 * 60 * 9 / 10, "valid {valid}");
    assert!(good as f64 > 0.99 * valid as f64, "good {good} of {valid}");
    Ok(())
}

/// A random-dot pair (150 × 40) with a slanted step in disparity: 7 px left of the
/// step (x < 60 + y), 12 px right of it, so that every path matters; with `eight_bit`
/// the dots are 8-bit values scaled to 16 bits (the 8-bit census).
fn step_pair(eight_bit: bool) -> (GrayImage, GrayImage) {
    let (w, h) = (150usize, 40usize);
    let (l, _) = shifted_pair(w as u32 + 12, h as u32, 0);
    let scene: Vec<u16> = l
        .pixels()
        .iter()
        .map(|&p| if eight_bit { (p >> 8) * 257 } else { p })
        .collect();
    let left: Vec<u16> = (0..h)
        .flat_map(|y| scene[y * (w + 12)..y * (w + 12) + w].iter().copied())
        .collect();
    // Right pixel x sees the scene point of left pixel x + d.
    let right: Vec<u16> = (0..h)
        .flat_map(|y| (0..w).map(move |x| (y, x)))
        .map(|(y, x)| scene[y * (w + 12) + x + if x < 60 + y { 7 } else { 12 }])
        .collect();
    (
        GrayImage::from_vec(w as u32, h as u32, left).expect("size"),
        GrayImage::from_vec(w as u32, h as u32, right).expect("size"),
    )
}

#[test]
fn every_scheme_finds_the_step() -> Result<(), StereoError> {
    for eight_bit in [false, true] {
        let (l, r) = step_pair(eight_bit);
        for paths in [
            SgmPaths::Three,
            SgmPaths::Five,
            SgmPaths::Four,
            SgmPaths::Eight,
        ] {
            let config = StereoConfig {
                max_disparity: 32,
                paths,
                ..Default::default()
            };
            let mut m = StereoMatcher::new(150, 40, config)?;
            let disp = m.disparity_from_stereo(&l, &r)?;
            // Right of the left margin (the first 12 columns see no match), away from
            // the step's occlusion: the true disparity within half a pixel (all four
            // schemes: 95-96 % of the valid pixels).
            let (mut good, mut valid, mut total) = (0, 0, 0);
            for v in 0..40u32 {
                for u in 16..150u32 {
                    let step = 60 + v;
                    if u + 14 > step && u < step + 2 {
                        continue;
                    }
                    total += 1;
                    let truth = if u < step { 7.0 } else { 12.0 };
                    if let Some(d) = disp.get(u, v) {
                        valid += 1;
                        good += usize::from((d - truth).abs() < 0.5);
                    }
                }
            }
            assert!(
                valid * 10 > total * 9 && good * 100 > valid * 94,
                "{paths:?} (8-bit {eight_bit}): {good} good of {valid} valid, {total} pixels"
            );
        }
    }
    Ok(())
}

#[test]
fn matches_need_both_census_windows_inside() -> Result<(), StereoError> {
    // Constant shift 9: left pixel x matches right pixel x − 9. No disparity where
    // either window is clamped (x < 4 + 9, or within 4 px of the right edge); found
    // just inside.
    let (l, r) = shifted_pair(160, 60, 9);
    let config = StereoConfig {
        max_disparity: 32,
        ..Default::default()
    };
    let mut m = StereoMatcher::new(160, 60, config)?;
    let disp = m.disparity_from_stereo(&l, &r)?;
    for v in 4..56 {
        for u in (0..13).chain(156..160) {
            assert_eq!(disp.get(u, v), None, "({u}, {v})");
        }
    }
    let inside = (4..56).filter(|&v| disp.get(14, v).is_some()).count();
    assert!(inside > 40, "{inside} rows matched at u = 14");
    Ok(())
}

#[test]
fn four_path_schemes_agree() -> Result<(), StereoError> {
    let (w, h) = (150usize, 40usize);
    let (l, right) = step_pair(false);
    let config = StereoConfig {
        max_disparity: 32,
        paths: SgmPaths::Four,
        ..Default::default()
    };
    let mut m = StereoMatcher::new(w as u32, h as u32, config)?;
    let four = m.disparity_from_stereo(&l, &right)?.clone();
    m.stored = vec![0; w * h * 32];
    m.aggregate_sums_and_select(false);
    let sums = m.disparity.clone();
    // The filters after the selection run in `disparity_from_stereo` only; compare the
    // selections (the four-path result before its filters equals `sums`).
    m.aggregate_four_and_select();
    assert_eq!(m.disparity.values(), sums.values());
    // Not a vacuous comparison: both disparities are found.
    let near = |v: f32| {
        sums.values()
            .iter()
            .filter(|&&d| (d - v).abs() < 0.5)
            .count()
    };
    assert!(
        near(7.0) > 1000 && near(12.0) > 1000,
        "{} {}",
        near(7.0),
        near(12.0)
    );
    assert!(four.valid_fraction() > 0.3, "{}", four.valid_fraction());
    Ok(())
}

#[test]
fn rejects_wrong_size_and_bad_config() {
    assert!(
        StereoMatcher::new(
            100,
            50,
            StereoConfig {
                max_disparity: 20,
                ..Default::default()
            }
        )
        .is_err()
    );
    assert!(
        StereoMatcher::new(
            100,
            50,
            StereoConfig {
                p1: 50,
                p2: 40,
                ..Default::default()
            }
        )
        .is_err()
    );
    // One path's cost must fit a u8 lane: P2 = 192 would overflow it, 191 does not.
    let with_p2 = |p2| {
        StereoMatcher::new(
            100,
            50,
            StereoConfig {
                max_disparity: 32,
                p2,
                ..Default::default()
            },
        )
    };
    assert!(matches!(
        with_p2(MAX_P2 + 1),
        Err(StereoError::Penalties { p2: 192, .. })
    ));
    assert!(with_p2(MAX_P2).is_ok());
    // Packed winners hold disparities below 1024.
    assert!(matches!(
        StereoMatcher::new(
            2000,
            50,
            StereoConfig {
                max_disparity: 1040,
                ..Default::default()
            }
        ),
        Err(StereoError::Range { .. })
    ));
    let mut m = StereoMatcher::new(
        100,
        50,
        StereoConfig {
            max_disparity: 32,
            ..Default::default()
        },
    )
    .expect("valid");
    let a = GrayImage::from_vec(100, 50, vec![0; 5000]).expect("size");
    let b = GrayImage::from_vec(90, 50, vec![0; 4500]).expect("size");
    let err = m.disparity_from_stereo(&a, &b).expect_err("size mismatch");
    assert!(err.to_string().contains("right image is 90x50"), "{err}");
}

#[test]
fn textureless_pair_is_marked_invalid() -> Result<(), StereoError> {
    let img = GrayImage::from_vec(120, 40, vec![30000; 4800]).expect("size");
    let mut m = StereoMatcher::new(
        120,
        40,
        StereoConfig {
            max_disparity: 32,
            ..Default::default()
        },
    )?;
    let disp = m.disparity_from_stereo(&img, &img)?;
    assert!(disp.valid_fraction() < 0.01, "{}", disp.valid_fraction());
    Ok(())
}

#[test]
fn speckles_are_whole_regions() -> Result<(), StereoError> {
    let (w, h) = (40usize, 20usize);
    let mut m = StereoMatcher::new(
        w as u32,
        h as u32,
        StereoConfig {
            max_disparity: 16,
            speckle_max_pixels: 20,
            speckle_max_step_px: 1.0,
            ..Default::default()
        },
    )?;
    let mut data = vec![INVALID_DISPARITY; w * h];
    // A U of 10 + 10 + 4 = 24 pixels whose arms (12 and 12 with the bottom's corners)
    // meet only in the bottom row: one region, kept.
    for y in 0..10 {
        data[y * w + 2] = 5.0;
        data[y * w + 5] = 5.5;
    }
    for x in 2..=5 {
        data[10 * w + x] = 5.0 + 0.1 * x as f32;
    }
    // An island of 6 pixels: removed.
    for x in 20..26 {
        data[3 * w + x] = 9.0;
    }
    // Two touching rows of 15 whose values differ by 3 px: two regions of 15, removed
    // (as one region of 30 they would stay).
    for x in 10..25 {
        data[15 * w + x] = 2.0;
        data[16 * w + x] = 5.0;
    }
    m.disparity.data.copy_from_slice(&data);
    m.remove_speckles();
    let out = m.disparity.values();
    assert_eq!(out[2], 5.0, "U arm kept");
    assert_eq!(out[9 * w + 5], 5.5, "other U arm kept");
    assert_eq!(out[10 * w + 3], 5.0 + 0.3, "U bottom kept");
    assert_eq!(out[3 * w + 22], INVALID_DISPARITY, "island removed");
    assert_eq!(out[15 * w + 12], INVALID_DISPARITY, "step splits regions");
    assert_eq!(out[16 * w + 12], INVALID_DISPARITY, "step splits regions");
    let kept = out.iter().filter(|&&d| d >= 0.0).count();
    assert_eq!(kept, 24, "exactly the U survives");
    Ok(())
}

/// A xorshift64 sequence from `seed` (test data without a dependency).
fn xorshift(mut state: u64) -> impl FnMut() -> u64 {
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}

/// A sweep state with every buffer the kernel comparisons touch.
const ROW_TEST_BUFFERS: SweepBuffers = SweepBuffers {
    diagonals: false,
    sums: false,
    row_costs: true,
};

/// Path parameters of a three-path row of `w` pixels, `d` disparities.
fn row_params(w: usize, d: usize, p1: u8, p2: u8) -> SweepParams {
    SweepParams {
        width: w,
        d,
        p1,
        p2,
        diagonals: false,
        uniqueness: 10,
        lr_max_diff: 1.0,
        kernel: CostKernel::Portable,
    }
}

/// Both cost kernels give every pixel's Hamming distances against the right pixel
/// x − d (stored mirrored) and the out-of-view cost beyond the image's left edge. On a
/// CPU without AVX-512 VPOPCNTDQ both runs take the portable cost code.
#[test]
fn cost_kernels_match_the_definition() {
    let w = 300;
    let mut random = xorshift(0x9e37_79b9_7f4a_7c15);
    let mut next = move || random() & ((1 << CENSUS_BITS) - 1);
    let left: Vec<u64> = (0..w).map(|_| next()).collect();
    let right: Vec<u64> = (0..w).map(|_| next()).collect();
    let mirrored: Vec<u64> = right.iter().rev().copied().collect();
    for kernel in [CostKernel::Portable, CostKernel::detect()] {
        // Whole registers of 64 (64, 128), a remainder (80), none whole (48).
        for d in [64, 128, 80, 48] {
            let mut out = vec![0u8; w * d];
            match d {
                64 => kernel.costs_of_row(&left, &mirrored, Fixed::<64>, &mut out),
                128 => kernel.costs_of_row(&left, &mirrored, Fixed::<128>, &mut out),
                _ => kernel.costs_of_row(&left, &mirrored, Runtime(d), &mut out),
            }
            for x in 0..w {
                for k in 0..d {
                    let want = match x.checked_sub(k) {
                        Some(xr) => (left[x] ^ right[xr]).count_ones() as u8,
                        None => COST_OUT_OF_VIEW,
                    };
                    assert_eq!(out[x * d + k], want, "{kernel:?}, D {d}, x {x}, d {k}");
                }
            }
        }
    }
}

/// The SSE horizontal paths equal the portable ones, lane for lane, on random costs
/// (every cost 0..=64 as the census gives, with P1 and P2 at the extremes).
#[test]
fn horizontal_path_kernels_agree() {
    let w = 97;
    let mut next = xorshift(0x2545_f491_4f6c_dd1d);
    for (d, p1, p2) in [
        (64, 7, 86),
        (128, 1, 2),
        (48, 30, MAX_P2 as u8),
        (16, 5, 40),
    ] {
        let cost: Vec<u8> = (0..w * d).map(|_| (next() % 65) as u8).collect();
        let p = row_params(w, d, p1, p2);
        let mut portable = SweepState::new(w, d, ROW_TEST_BUFFERS);
        horizontal_rows_portable(&p, Runtime(d), &mut portable, &cost);
        let mut chosen = SweepState::new(w, d, ROW_TEST_BUFFERS);
        match d {
            64 => horizontal_rows(&p, Fixed::<64>, &mut chosen, &cost),
            128 => horizontal_rows(&p, Fixed::<128>, &mut chosen, &cost),
            _ => horizontal_rows(&p, Runtime(d), &mut chosen, &cost),
        }
        assert_eq!(chosen.left_to_right, portable.left_to_right, "D {d}");
        assert_eq!(chosen.right_to_left, portable.right_to_left, "D {d}");
        // Not all costs the same: the paths did aggregate.
        assert_ne!(portable.left_to_right[w * d - d..], cost[w * d - d..]);
    }
}

/// The SSE downward path with its packed sums equals the portable one over a few rows
/// (the first from zeros), with and without the sum.
#[test]
fn downward_path_kernels_agree() {
    let w = 61;
    let mut random = xorshift(0x6a09_e667_f3bc_c909);
    let mut next = move |below: u64| (random() % below) as u8;
    for (d, p1, p2) in [(64, 7, 86), (128, 1, 2), (48, 30, MAX_P2 as u8)] {
        let p = row_params(w, d, p1, p2);
        let (mut portable, mut chosen) = (
            SweepState::new(w, d, ROW_TEST_BUFFERS),
            SweepState::new(w, d, ROW_TEST_BUFFERS),
        );
        for row in 0..4 {
            let cost: Vec<u8> = (0..w * d).map(|_| next(65)).collect();
            let path_max = 65 + u64::from(p2);
            let l2r: Vec<u8> = (0..w * d).map(|_| next(path_max)).collect();
            let r2l: Vec<u8> = (0..w * d).map(|_| next(path_max)).collect();
            for st in [&mut portable, &mut chosen] {
                st.left_to_right.clone_from(&l2r);
                st.right_to_left.clone_from(&r2l);
            }
            let first = row == 0;
            if row == 2 {
                downward_row_portable::<false>(&p, Runtime(d), &mut portable, &cost, first);
                downward_row::<false>(&p, Runtime(d), &mut chosen, &cost, first);
            } else {
                downward_row_portable::<true>(&p, Runtime(d), &mut portable, &cost, first);
                match d {
                    64 => downward_row::<true>(&p, Fixed::<64>, &mut chosen, &cost, first),
                    128 => downward_row::<true>(&p, Fixed::<128>, &mut chosen, &cost, first),
                    _ => downward_row::<true>(&p, Runtime(d), &mut chosen, &cost, first),
                }
                assert_eq!(chosen.total, portable.total, "D {d}, row {row}");
                assert_eq!(chosen.best, portable.best, "D {d}, row {row}");
            }
            assert_eq!(chosen.prev[0], portable.prev[0], "D {d}, row {row}");
            assert_eq!(chosen.prev_min[0], portable.prev_min[0], "D {d}, row {row}");
        }
    }
}

#[test]
fn eight_bit_census_matches_sixteen_bit() {
    // Same comparisons in either lane width: every Hamming distance agrees (the bit
    // orders differ), interior and border pixels alike.
    let (w, h) = (37usize, 21usize);
    let (l, _) = shifted_pair(w as u32, h as u32, 0);
    let img8: Vec<u8> = l.pixels().iter().map(|&p| (p >> 8) as u8).collect();
    let img16: Vec<u16> = img8.iter().map(|&p| u16::from(p) * 257).collect();
    let mut sig8 = vec![0u64; w * h];
    let mut sig16 = vec![0u64; w * h];
    let bands = h.div_ceil(CENSUS_BAND_ROWS);
    let mut words8 = vec![0u8; bands * <u8 as CensusPixel>::GROUPS * w];
    let mut words16 = vec![0u16; bands * <u16 as CensusPixel>::GROUPS * w];
    // The 8-bit census in the kernel this CPU runs, the 16-bit one in both.
    let kernel = CostKernel::detect();
    census_transform(kernel, &img8, w, h, false, &mut words8, &mut sig8);
    census_transform(kernel, &img16, w, h, false, &mut words16, &mut sig16);
    let mut portable16 = vec![0u64; w * h];
    let portable = CostKernel::Portable;
    census_transform(portable, &img16, w, h, false, &mut words16, &mut portable16);
    assert_eq!(sig16, portable16);
    let mut differing = 0;
    for i in 0..w * h {
        assert_eq!(sig8[i].count_ones(), sig16[i].count_ones(), "pixel {i}");
        for j in [0, w / 2, w * h / 2, w * h - 1, (i * 7 + 3) % (w * h)] {
            let (a, b) = (
                (sig8[i] ^ sig8[j]).count_ones(),
                (sig16[i] ^ sig16[j]).count_ones(),
            );
            assert_eq!(a, b, "pixels {i} and {j}");
            differing += usize::from(a > 0);
        }
    }
    assert!(differing > 4 * w * h, "{differing} pairs differ");
}

#[test]
fn speckle_bands_match_a_flood_fill() -> Result<(), StereoError> {
    // Random blobs of a few disparity levels with holes: many regions of all sizes,
    // most of them crossing the bands' seams.
    let (w, h) = (64usize, 45usize);
    let mut seed = 99u32;
    let mut rnd = move || {
        seed ^= seed << 13;
        seed ^= seed >> 17;
        seed ^= seed << 5;
        seed
    };
    // Blocks of 4 × 3 pixels (12: at the size limit) at one of four levels, of which
    // two are joined (0.5 px apart), with one pixel in eight missing.
    let levels = [0.0, 0.5, 2.0, 4.0];
    let block: Vec<f32> = (0..(w / 4) * (h / 3))
        .map(|_| levels[(rnd() % 4) as usize])
        .collect();
    let data: Vec<f32> = (0..w * h)
        .map(|i| match rnd() % 8 {
            0 => INVALID_DISPARITY,
            _ => block[(i / w / 3) * (w / 4) + (i % w) / 4] + 10.0,
        })
        .collect();
    let config = StereoConfig {
        max_disparity: 16,
        speckle_max_pixels: 12,
        speckle_max_step_px: 1.0,
        ..Default::default()
    };
    // Reference: 4-connected flood fill.
    let mut expected = data.clone();
    let mut seen = vec![false; w * h];
    for start in 0..w * h {
        if seen[start] || data[start] < 0.0 {
            continue;
        }
        let (mut region, mut stack) = (vec![start], vec![start]);
        seen[start] = true;
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let mut near = Vec::new();
            if x > 0 {
                near.push(i - 1);
            }
            if x + 1 < w {
                near.push(i + 1);
            }
            if y > 0 {
                near.push(i - w);
            }
            if y + 1 < h {
                near.push(i + w);
            }
            for j in near {
                if !seen[j] && data[j] >= 0.0 && (data[j] - data[i]).abs() <= 1.0 {
                    seen[j] = true;
                    region.push(j);
                    stack.push(j);
                }
            }
        }
        if region.len() < 12 {
            for i in region {
                expected[i] = INVALID_DISPARITY;
            }
        }
    }
    let removed = data.iter().zip(&expected).filter(|(a, b)| a != b).count();
    assert!(
        removed > 200 && removed < w * h / 2,
        "{removed} pixels removed"
    );
    for bands in [1, 2, 3, 7, 45] {
        let mut m = StereoMatcher::new(w as u32, h as u32, config.clone())?;
        m.disparity.data.copy_from_slice(&data);
        m.remove_speckles_in_bands(bands);
        let wrong = (m.disparity.values().iter())
            .zip(&expected)
            .filter(|(a, b)| a != b)
            .count();
        assert_eq!(wrong, 0, "{bands} bands: pixels unlike the flood fill");
    }
    Ok(())
}

/// The left edge's occlusion rule: a winner whose right pixel is also chosen with a
/// disparity its column could not search is dropped; the same pair of winners away from
/// the edge (both searchable there) is left to the left-right check, which both pass.
#[test]
fn a_right_pixel_claimed_by_an_unsearchable_nearer_surface_drops_the_far_winner() {
    let w = 200;
    let p = row_params(w, 32, 7, 86);
    // (x, d) pairs sharing one right pixel: a far winner and a nearer one 18 px to its right.
    for (far, near, far_kept) in [
        ((20, 7.0), (38, 25.0), false),
        ((100, 7.0), (118, 25.0), true),
    ] {
        let mut out = vec![INVALID_DISPARITY; w];
        let mut right = vec![i32::MAX; w];
        for (x, d) in [far, near] {
            out[x] = d;
            // Both agree with the right image's winner at their right pixel (as when the
            // right pixel's cheapest winner has the same disparity).
            right[x - d as usize] = d as i32;
        }
        let xr = far.0 - far.1 as usize;
        assert_eq!(xr, near.0 - near.1 as usize);
        // The right pixel's winner is the far one: the near winner fails the left-right
        // check either way, the rule decides the far one.
        right[xr] = far.1 as i32;
        let mut nearest = vec![0; w];
        check_row(&p, &right, &mut nearest, &mut out);
        assert_eq!(
            out[far.0] != INVALID_DISPARITY,
            far_kept,
            "far winner at x {}: {}",
            far.0,
            out[far.0]
        );
        assert_eq!(
            out[near.0], INVALID_DISPARITY,
            "near winner: left-right check"
        );
    }
}
