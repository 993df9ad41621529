//! `dce completions bash|zsh|fish|powershell|elvish` (a completion script on stdout) and
//! `dce man --out DIR` (a roff man page per command), both generated from the clap definitions
//! (the `clap::Command` of the whole command line, which `cli.rs` hands in), so they never fall
//! behind the options.

use std::path::PathBuf;

use anyhow::Context as _;

use super::{Context, Outcome};

#[derive(Debug, clap::Args)]
pub struct CompletionsArgs {
    /// The shell to complete for.
    #[arg(value_enum)]
    pub shell: clap_complete::Shell,
}

#[derive(Debug, clap::Args)]
pub struct ManArgs {
    /// Folder to write `dce.1` and one `dce-COMMAND.1` per subcommand into (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

/// The completion script of `cmd` (dce's whole command line).
pub fn completions(args: &CompletionsArgs, mut cmd: clap::Command) -> anyhow::Result<Outcome> {
    clap_complete::generate(args.shell, &mut cmd, "dce", &mut std::io::stdout());
    Ok(Outcome::Success)
}

/// The man pages of `cmd` (dce's whole command line) and of each of its subcommands.
pub fn man(args: &ManArgs, cmd: clap::Command, ctx: &Context) -> anyhow::Result<Outcome> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    // A page's title is its command's name; clap wants a &'static str there, and this process
    // ends right after writing the pages.
    let titled = |c: &clap::Command, name: &str| {
        c.clone()
            .name(&*Box::leak(name.to_string().into_boxed_str()))
    };
    let mut pages = vec![("dce".to_string(), cmd.clone())];
    for sub in cmd.get_subcommands() {
        let name = format!("dce-{}", sub.get_name());
        pages.push((name.clone(), titled(sub, &name)));
        for subsub in sub.get_subcommands() {
            let name = format!("dce-{}-{}", sub.get_name(), subsub.get_name());
            pages.push((name.clone(), titled(subsub, &name)));
        }
    }
    for (name, page) in &pages {
        let mut bytes = Vec::new();
        clap_mangen::Man::new(page.clone())
            .render(&mut bytes)
            .with_context(|| format!("rendering the man page of {name}"))?;
        let path = args.out.join(format!("{name}.1"));
        crate::plot::write_atomically(&path, &bytes)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    ctx.say(format!(
        "{} man pages -> {} (try: man -l {}/dce.1)",
        pages.len(),
        args.out.display(),
        args.out.display()
    ));
    Ok(Outcome::Success)
}
