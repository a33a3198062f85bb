//! `.npz` reading and writing of [`AebSet`]s (schema in the [module doc](super)).

use std::fs::File;
use std::io::{BufWriter, Read, Seek};
use std::path::Path;

use crate::npz::{NpzArchive, NpzWriter};
use anyhow::{Context, Result, anyhow, bail, ensure};

use super::collision::{OBS_TIMES, OrientedBox};
use super::scenario::{AebSet, Kind, MAX_OBS, Sample, TpScenario};
use crate::types::{HISTORY_LEN, History, Indicator, STEPS, VehicleType};

/// Writes `set` to `path`: deflated, with fixed entry timestamps, so that the same set gives
/// the same bytes.
pub fn write_set(path: &Path, set: &AebSet) -> Result<()> {
    let file = File::create(path).with_context(|| format!("creating {}", path.display()))?;
    let mut npz = NpzWriter::new(BufWriter::new(file));
    let s = &set.samples;
    let n = s.len() as u64;
    let put_f32 = |npz: &mut NpzWriter<_>, name: &str, shape: &[u64], data: Vec<f32>| {
        write_array(npz, name, shape, &data).with_context(|| format!("{}: {name}", path.display()))
    };
    put_f32(
        &mut npz,
        "speed",
        &[n, 12],
        s.iter().flat_map(|x| x.history.speed).collect(),
    )?;
    put_f32(
        &mut npz,
        "curvature",
        &[n, 12],
        s.iter().flat_map(|x| x.history.curvature).collect(),
    )?;
    let mut obs = Vec::with_capacity(s.len() * MAX_OBS * OBS_TIMES * 5);
    for x in s {
        for i in 0..MAX_OBS {
            for t in 0..OBS_TIMES {
                obs.extend(x.obstacles.get(i).map_or([0.0; 5], |o| o[t].to_array()));
            }
        }
    }
    put_f32(
        &mut npz,
        "obstacles",
        &[n, MAX_OBS as u64, OBS_TIMES as u64, 5],
        obs,
    )?;
    put_f32(
        &mut npz,
        "future",
        &[n, STEPS as u64, 2],
        s.iter()
            .flat_map(|x| x.future.into_iter().flatten())
            .collect(),
    )?;
    put_f32(&mut npz, "time", &[n], s.iter().map(|x| x.time).collect())?;
    let sc = &set.scenarios;
    let m = sc.len() as u64;
    put_f32(
        &mut npz,
        "collision_time",
        &[m],
        sc.iter().map(|x| x.collision_time).collect(),
    )?;
    put_f32(
        &mut npz,
        "expert_time",
        &[m],
        sc.iter().map(|x| x.expert_time).collect(),
    )?;
    let put_u8 = |npz: &mut NpzWriter<_>, name: &str, shape: &[u64], data: Vec<u8>| {
        write_array(npz, name, shape, &data).with_context(|| format!("{}: {name}", path.display()))
    };
    put_u8(
        &mut npz,
        "indicator",
        &[n, 12],
        s.iter()
            .flat_map(|x| x.history.indicator.map(|i| i.code() as u8))
            .collect(),
    )?;
    put_u8(
        &mut npz,
        "vehicle_type",
        &[n],
        s.iter()
            .map(|x| x.history.vehicle_type.code() as u8)
            .collect(),
    )?;
    put_u8(
        &mut npz,
        "n_obstacles",
        &[n],
        s.iter()
            .map(|x| x.obstacles.len().min(MAX_OBS) as u8)
            .collect(),
    )?;
    put_u8(
        &mut npz,
        "kind",
        &[n],
        s.iter().map(|x| x.kind.code()).collect(),
    )?;
    put_u8(
        &mut npz,
        "scenario_kind",
        &[m],
        sc.iter().map(|x| x.kind.code()).collect(),
    )?;
    let ids: Vec<i32> = s.iter().map(|x| x.scenario as i32).collect();
    write_array(&mut npz, "scenario", &[n], &ids)
        .with_context(|| format!("{}: scenario", path.display()))?;
    npz.finish()
        .with_context(|| format!("finishing {}", path.display()))?;
    Ok(())
}

fn write_array<T, W>(npz: &mut NpzWriter<W>, name: &str, shape: &[u64], data: &[T]) -> Result<()>
where
    T: npyz::AutoSerialize + Copy,
    W: std::io::Write + Seek,
{
    npz.put(name, shape, data.iter().copied())?;
    Ok(())
}

fn read_array<T: npyz::Deserialize, R: Read + Seek>(
    npz: &mut NpzArchive<R>,
    file: &Path,
    name: &str,
    shape: &[Option<u64>],
) -> Result<(Vec<T>, Vec<u64>)> {
    let ctx = || format!("{}: array `{name}`", file.display());
    let npy = npz
        .by_name(name)
        .with_context(ctx)?
        .ok_or_else(|| anyhow!("{}: missing", ctx()))?;
    let got = npy.shape().to_vec();
    let matches = got.len() == shape.len()
        && got
            .iter()
            .zip(shape)
            .all(|(g, want)| want.is_none_or(|w| w == *g));
    ensure!(matches, "{}: shape {got:?}, expected {shape:?}", ctx());
    let data = npy.into_vec::<T>().with_context(ctx)?;
    Ok((data, got))
}

/// Reads a set written by [`write_set`]. Wrong shapes, dtypes, codes or indices are errors
/// naming the file and the array.
pub fn read_set(path: &Path) -> Result<AebSet> {
    let mut npz = NpzArchive::open(path).with_context(|| format!("opening {}", path.display()))?;
    let z = &mut npz;
    let (speed, sh) = read_array::<f32, _>(z, path, "speed", &[None, Some(HISTORY_LEN as u64)])?;
    let n = sh[0];
    let (r, c) = (Some(n), Some(HISTORY_LEN as u64));
    let (curvature, _) = read_array::<f32, _>(z, path, "curvature", &[r, c])?;
    let (indicator, _) = read_array::<u8, _>(z, path, "indicator", &[r, c])?;
    let (vehicle, _) = read_array::<u8, _>(z, path, "vehicle_type", &[r])?;
    let (n_obs, _) = read_array::<u8, _>(z, path, "n_obstacles", &[r])?;
    let shape = [r, Some(MAX_OBS as u64), Some(OBS_TIMES as u64), Some(5)];
    let (obs, _) = read_array::<f32, _>(z, path, "obstacles", &shape)?;
    let (future, _) = read_array::<f32, _>(z, path, "future", &[r, Some(STEPS as u64), Some(2)])?;
    let (kind, _) = read_array::<u8, _>(z, path, "kind", &[r])?;
    let (scenario, _) = read_array::<i32, _>(z, path, "scenario", &[r])?;
    let (time, _) = read_array::<f32, _>(z, path, "time", &[r])?;
    let (ct, sh) = read_array::<f32, _>(z, path, "collision_time", &[None])?;
    let m = Some(sh[0]);
    let (et, _) = read_array::<f32, _>(z, path, "expert_time", &[m])?;
    let (sk, _) = read_array::<u8, _>(z, path, "scenario_kind", &[m])?;

    let bad = |field: &str, row: usize, what: String| {
        anyhow!("{}: array `{field}` row {row}: {what}", path.display())
    };
    let mut set = AebSet::default();
    for (i, ((&k, &c), &e)) in sk.iter().zip(&ct).zip(&et).enumerate() {
        let kind = Kind::from_code(k)
            .ok_or_else(|| bad("scenario_kind", i, format!("unknown code {k}")))?;
        set.scenarios.push(TpScenario {
            kind,
            collision_time: c,
            expert_time: e,
        });
    }
    for i in 0..n as usize {
        let mut h = History::default();
        let row = i * HISTORY_LEN..(i + 1) * HISTORY_LEN;
        h.speed.copy_from_slice(&speed[row.clone()]);
        h.curvature.copy_from_slice(&curvature[row.clone()]);
        for (dst, &code) in h.indicator.iter_mut().zip(&indicator[row]) {
            *dst = Indicator::from_code(code.into())
                .ok_or_else(|| bad("indicator", i, format!("unknown code {code}")))?;
        }
        h.vehicle_type = VehicleType::from_code(vehicle[i].into())
            .ok_or_else(|| bad("vehicle_type", i, format!("unknown code {}", vehicle[i])))?;
        let count = usize::from(n_obs[i]);
        if count > MAX_OBS {
            bail!(bad("n_obstacles", i, format!("{count} > {MAX_OBS}")));
        }
        let per_row = MAX_OBS * OBS_TIMES * 5;
        let mut obstacles = Vec::with_capacity(count);
        for o in 0..count {
            let mut track = [OrientedBox::default(); OBS_TIMES];
            for (t, b) in track.iter_mut().enumerate() {
                let at = i * per_row + (o * OBS_TIMES + t) * 5;
                let mut a = [0.0; 5];
                a.copy_from_slice(&obs[at..at + 5]);
                *b = OrientedBox::from_array(a);
            }
            obstacles.push(track);
        }
        let mut fut = [[0.0; 2]; STEPS];
        for (j, w) in fut.iter_mut().enumerate() {
            let at = (i * STEPS + j) * 2;
            *w = [future[at], future[at + 1]];
        }
        let kind = Kind::from_code(kind[i])
            .ok_or_else(|| bad("kind", i, format!("unknown code {}", kind[i])))?;
        let sc = scenario[i];
        if kind.is_tp() && !(0..set.scenarios.len() as i64).contains(&i64::from(sc)) {
            bail!(bad(
                "scenario",
                i,
                format!("{sc} outside 0..{}", set.scenarios.len())
            ));
        }
        set.samples.push(Sample {
            history: h,
            obstacles,
            future: fut,
            kind,
            scenario: sc.max(0) as u32,
            time: time[i],
        });
    }
    Ok(set)
}
