//! `--part I/N` and `--part auto`: which slice of the rows this process builds.
//!
//! A row belongs to part `int.from_bytes(sha256(key)[:8], "big") % N` ([`dataset::part_of`]), so
//! parts are disjoint, cover every row, and a key always lands in the same part. `auto` reads the
//! scheduler's environment: Slurm job arrays (`SLURM_ARRAY_TASK_ID` − `SLURM_ARRAY_TASK_MIN` of
//! `SLURM_ARRAY_TASK_COUNT`) or Kubernetes Indexed Jobs (`JOB_COMPLETION_INDEX`, with N from
//! `--parts`).

use dataset::Part;

/// Parses `I/N` (0 ≤ I < N) or `auto`, reading the environment through `env` for `auto`.
pub fn parse(
    spec: &str,
    parts_flag: Option<u32>,
    env: &dyn Fn(&str) -> Option<String>,
) -> Result<Part, String> {
    if spec == "auto" {
        return from_env(parts_flag, env);
    }
    if parts_flag.is_some() {
        return Err(format!(
            "--parts is read only with --part auto; with --part {spec} the count is the N of I/N"
        ));
    }
    let (i, n) = spec
        .split_once('/')
        .ok_or_else(|| format!("--part `{spec}`: expected I/N (e.g. 0/8) or auto"))?;
    let index: u32 = i
        .trim()
        .parse()
        .map_err(|_| format!("--part `{spec}`: `{i}` is not a part index"))?;
    let count: u32 = n
        .trim()
        .parse()
        .map_err(|_| format!("--part `{spec}`: `{n}` is not a part count"))?;
    check(index, count, &format!("--part {spec}"))
}

fn check(index: u32, count: u32, what: &str) -> Result<Part, String> {
    if count == 0 {
        return Err(format!("{what}: the number of parts must be at least 1"));
    }
    if index >= count {
        return Err(format!(
            "{what}: part index {index} is not below the part count {count} (indices are 0-based)"
        ));
    }
    Ok(Part { index, count })
}

fn num(env: &dyn Fn(&str) -> Option<String>, var: &str) -> Result<Option<u32>, String> {
    match env(var) {
        None => Ok(None),
        Some(v) => v
            .trim()
            .parse()
            .map(Some)
            .map_err(|_| format!("{var}={v} is not a number")),
    }
}

fn from_env(parts_flag: Option<u32>, env: &dyn Fn(&str) -> Option<String>) -> Result<Part, String> {
    if let Some(id) = num(env, "SLURM_ARRAY_TASK_ID")? {
        let count = num(env, "SLURM_ARRAY_TASK_COUNT")?.or(parts_flag).ok_or(
            "SLURM_ARRAY_TASK_ID is set but SLURM_ARRAY_TASK_COUNT is not (pass --parts N)",
        )?;
        let min = num(env, "SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
        let index = id.checked_sub(min).ok_or(format!(
            "SLURM_ARRAY_TASK_ID={id} is below SLURM_ARRAY_TASK_MIN={min}"
        ))?;
        if let Some(step) = num(env, "SLURM_ARRAY_TASK_STEP")?.filter(|&s| s != 1) {
            return Err(format!(
                "SLURM_ARRAY_TASK_STEP={step}: use a contiguous array (--array=0-{})",
                count - 1
            ));
        }
        return check(index, count, "Slurm array task");
    }
    if let Some(index) = num(env, "JOB_COMPLETION_INDEX")? {
        let count = parts_flag
            .ok_or("JOB_COMPLETION_INDEX is set: pass --parts N (the Job's completions)")?;
        return check(index, count, "Kubernetes indexed job");
    }
    Err("--part auto: neither SLURM_ARRAY_TASK_ID nor JOB_COMPLETION_INDEX is set".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with(vars: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> {
        let vars: Vec<(String, String)> = vars
            .iter()
            .map(|(k, v)| (k.to_string(), v.to_string()))
            .collect();
        move |k| vars.iter().find(|(n, _)| n == k).map(|(_, v)| v.clone())
    }

    #[test]
    fn explicit_parts() {
        let none = with(&[]);
        assert_eq!(parse("2/3", None, &none), Ok(Part { index: 2, count: 3 }));
        assert!(
            parse("3/3", None, &none)
                .expect_err("must fail")
                .contains("0-based")
        );
        assert!(parse("0/0", None, &none).is_err());
        assert!(parse("x/3", None, &none).is_err());
        assert!(parse("3", None, &none).is_err());
    }

    #[test]
    fn slurm_arrays_with_and_without_an_offset() {
        let env = with(&[
            ("SLURM_ARRAY_TASK_ID", "4"),
            ("SLURM_ARRAY_TASK_COUNT", "8"),
        ]);
        assert_eq!(parse("auto", None, &env), Ok(Part { index: 4, count: 8 }));
        // --array=1-8: ids 1..8 map to parts 0..7.
        let env = with(&[
            ("SLURM_ARRAY_TASK_ID", "8"),
            ("SLURM_ARRAY_TASK_COUNT", "8"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
        ]);
        assert_eq!(parse("auto", None, &env), Ok(Part { index: 7, count: 8 }));
        let env = with(&[
            ("SLURM_ARRAY_TASK_ID", "2"),
            ("SLURM_ARRAY_TASK_COUNT", "4"),
            ("SLURM_ARRAY_TASK_STEP", "2"),
        ]);
        assert!(
            parse("auto", None, &env)
                .expect_err("must fail")
                .contains("STEP")
        );
    }

    #[test]
    fn kubernetes_indexed_jobs_need_the_count() {
        let env = with(&[("JOB_COMPLETION_INDEX", "3")]);
        assert_eq!(
            parse("auto", Some(5), &env),
            Ok(Part { index: 3, count: 5 })
        );
        assert!(
            parse("auto", None, &env)
                .expect_err("must fail")
                .contains("--parts")
        );
        assert!(parse("auto", Some(3), &env).is_err());
        assert!(
            parse("auto", Some(3), &with(&[]))
                .expect_err("must fail")
                .contains("neither")
        );
        assert!(parse("auto", None, &with(&[("JOB_COMPLETION_INDEX", "x")])).is_err());
    }
}
