//! `sdpf train`: the command line merged with its --config file, the run and what it prints.
use crate::args::{Cli, Cmd, TrainArgs};
use crate::filter::load_data;
use clap::{CommandFactory, FromArgMatches, Parser};
use sdpf::backend;
use sdpf::data::estimates::ensure_parent;
use sdpf::data::linear::{self, LinearSpec};
use sdpf::experiment::model_file::{DataRecord, ModelFile};
use sdpf::filter::{FilterConfig, Prior};
use sdpf::model::{Model, NfDpf, NfDpfSpec};
use sdpf::train::{self, job, TrainConfig};

/// The `sdpf train` flags that are not settings (never read from or written to a config).
const NOT_SETTINGS: [&str; 3] = ["config", "print-config", "help"];

/// The arguments of `sdpf train` with the keys of its --config file put before the command
/// line's own (later occurrences override), and the effective settings as a TOML table.
pub fn command_line(argv: Vec<std::ffi::OsString>) -> Result<(TrainArgs, toml::Table), String> {
    let first = Cli::try_parse_from(&argv).map_err(|e| e.to_string())?;
    let Some(Cmd::Train(a)) = first.cmd else {
        unreachable!("called for `sdpf train`")
    };
    let at = argv.iter().position(|s| s == "train").unwrap_or(1);
    let mut full: Vec<std::ffi::OsString> = argv[..=at].to_vec();
    if let Some(cfg) = &a.config {
        let f = cfg.display();
        let text = std::fs::read_to_string(cfg).map_err(|e| format!("{f}: {e}"))?;
        let table: toml::Table = text
            .parse()
            .map_err(|e| format!("{f}: not valid TOML: {e}"))?;
        let cmd = Cli::command();
        let train_cmd = cmd.find_subcommand("train").unwrap();
        let longs: Vec<&str> = train_cmd
            .get_arguments()
            .filter_map(|x| x.get_long())
            .filter(|l| !NOT_SETTINGS.contains(l))
            .collect();
        let flags = job::config_flags(&table, &longs, &f.to_string())?;
        full.extend(flags.into_iter().map(Into::into));
    }
    full.extend(argv[at + 1..].iter().cloned());
    let m = Cli::command()
        .try_get_matches_from(&full)
        .map_err(|e| match &a.config {
            Some(c) => format!(
                "{} (with the settings of {})",
                e.to_string().trim_end(),
                c.display()
            ),
            None => e.to_string(),
        })?;
    let cli = Cli::from_arg_matches(&m).map_err(|e| e.to_string())?;
    let Some(Cmd::Train(a)) = cli.cmd else {
        unreachable!()
    };
    let tm = m.subcommand_matches("train").unwrap();
    let cmd = Cli::command();
    let mut settings = toml::Table::new();
    for arg in cmd.find_subcommand("train").unwrap().get_arguments() {
        let (Some(long), id) = (arg.get_long(), arg.get_id().as_str()) else {
            continue;
        };
        if NOT_SETTINGS.contains(&long) {
            continue;
        }
        let Some(raw) = tm.get_raw(id) else {
            continue;
        };
        let vals: Vec<String> = raw.map(|v| v.to_string_lossy().into_owned()).collect();
        let Some(v) = vals.last() else { continue };
        let switch = matches!(arg.get_action(), clap::ArgAction::SetTrue);
        let value = job::setting_value(v, switch);
        settings.insert(long.to_string(), value);
    }
    Ok((a, settings))
}

/// Run `sdpf train` with its effective settings (`command_line`).
pub fn run(a: &TrainArgs, settings: &toml::Table) -> Result<(), String> {
    if a.print_config {
        print!("{}", toml::to_string(settings).map_err(|e| e.to_string())?);
        return Ok(());
    }
    let data = match &a.data {
        Some(p) => load_data(p)?,
        None => linear::simulate(&LinearSpec {
            d: a.dim,
            seed: a.seed,
            ..Default::default()
        }),
    };
    let data_name = a
        .data
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|| data.name.clone());
    if data.states.is_none() {
        return Err(format!(
            "{data_name}: no `states`: training needs the state dimension, so label at least \
             one step (the other steps may be null)"
        ));
    }
    train::training_labels(&data, a.ratio, 0)?;
    if a.particles == 0 {
        return Err("--particles must be at least 1, got 0".into());
    }
    let valid = match &a.valid {
        Some(vp) => Some((vp.as_path(), load_data(vp)?)),
        None => None,
    };
    let (tr, va, te) = job::split(&data, &data_name, valid)?;
    let (tr, va) = (&tr, &va);
    let mut spec = NfDpfSpec::new(data.d, data.m);
    spec.bootstrap = a.bootstrap;
    let model = Model::Nf(NfDpf::new(spec));
    let Model::Nf(nf) = &model else {
        unreachable!()
    };
    let p0: Vec<f64> = nf.init_params(a.seed).iter().map(|&v| v as f64).collect();
    let prior = job::initial_prior(tr, &data).unwrap_or_else(|| {
        println!(
            "{data_name} has no labels: the initial particles are standard normal in each \
             state coordinate"
        );
        Prior::standard_normal(data.d)
    });
    let metric = train::ValMetric::of(va);
    if metric == train::ValMetric::NegElbo {
        println!(
            "the validation data has no labels: the best parameters are chosen by the \
             unsupervised objective (-ELBO per trajectory) instead of the validation RMSE"
        );
    }
    let cfg = TrainConfig {
        method: a.method.into(),
        ratio: a.ratio,
        lambda: a.lambda,
        iterations: a.iterations,
        lr: a.lr,
        batch: a.batch,
        filter: FilterConfig {
            n: a.particles,
            kappa: a.kappa,
            alpha: a.alpha,
            seed: a.seed,
            pl_block: 10,
        },
        val_every: a.val_every,
        patience: a.patience,
        seed: a.seed,
        clip: a.clip,
        warmup: a.warmup,
        bptt: a.bptt,
        ..Default::default()
    };
    let mut bk = backend::make(&(&a.backend).into(), false)?;
    let bar = indicatif::ProgressBar::new(a.iterations as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{bar:40} {pos}/{len} iterations, {elapsed} (left {eta}) {msg}",
        )
        .unwrap(),
    );
    let mut last_val = f64::NAN;
    let t0 = std::time::Instant::now();
    let res = train::train(
        bk.as_mut(),
        &model,
        p0,
        tr,
        va,
        &prior,
        &cfg,
        &mut |it, loss, val| {
            if let Some(v) = val {
                last_val = v;
            }
            bar.set_position(it as u64);
            bar.set_message(format!(
                "loss {loss:.4} val {} {last_val:.4}",
                metric.name()
            ));
        },
    )
    .map_err(|e| e.to_string())?;
    bar.finish();
    for r in &res.recoveries {
        eprintln!("warning: numerical failure during training, recovered: {r}");
    }
    let secs = t0.elapsed().as_secs_f64();
    let test_cfg = FilterConfig {
        seed: a.seed + 12345,
        ..cfg.filter.clone()
    };
    let test_rmse = match &te {
        Some(te) if te.n_labels() > 0 => Some(
            train::evaluate(bk.as_mut(), &model, &res.best_params, te, &prior, &test_cfg)
                .map_err(|e| e.to_string())?,
        ),
        _ => None,
    };
    let test_text = match (&te, test_rmse) {
        (_, Some(r)) => format!("test RMSE {r:.4}"),
        (Some(_), None) => "no test RMSE (the test part has no labels)".to_string(),
        (None, None) => "no test set (--valid given)".to_string(),
    };
    println!(
        "{} ratio {} lambda {}: validation {} {:.4} -> {:.4} (best at iteration {}), {}, {} labels, {:.1} s on {}",
        cfg.method.name(),
        a.ratio,
        a.lambda,
        metric.name(),
        res.initial_val_rmse,
        res.best_val_rmse,
        res.best_iter,
        test_text,
        res.labels,
        secs,
        bk.name()
    );
    let outcome = job::Outcome {
        res: &res,
        metric,
        test_rmse,
        seconds: secs,
        backend: bk.name(),
    };
    ensure_parent(&a.out)?;
    let out = job::result_json(&cfg, &data.name, &outcome);
    sdpf::data::estimates::write_atomic(
        &a.out,
        serde_json::to_string_pretty(&out).unwrap().as_bytes(),
    )?;
    println!("wrote {}", a.out.display());
    if let Some(mp) = &a.model_out {
        ensure_parent(mp)?;
        let mut data_records = vec![];
        if let Some(p) = &a.data {
            data_records.push(DataRecord::of("train", p, &data)?);
        }
        if let Some(p) = &a.valid {
            data_records.push(DataRecord::of("valid", p, va)?);
        }
        let mf = ModelFile::trained(&model, settings, data_records, &outcome)?;
        mf.save(mp)?;
        println!("wrote {}", mp.display());
    }
    Ok(())
}
