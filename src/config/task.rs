//! `[task]`: what the loop regulates or tracks, validated into [`TaskSpec`].

use super::{ConfigError, Layout, Model, RawConfig, Source, TaskKind, TaskSpec};

pub(super) fn task_spec(
    raw: &RawConfig,
    src: &Source<'_>,
    model: &dyn Model,
) -> Result<TaskSpec, ConfigError> {
    let names = model.state_names();
    // A built-in plant's task is the chapter's (θ for the beams, the rectangle for the
    // arm). A custom plant declares none: with more than one coordinate, which one is
    // regulated changes what every figure means, so it must be named.
    let layout = Layout::of(model).map_err(|e| src.key("plant", e.to_string()))?;
    let candidates: Vec<&str> = layout.measured().iter().map(|&s| names[s]).collect();
    let unnamed = |key: &str| {
        src.key(
            key,
            format!(
                "name the coordinate to regulate: `channel = \"…\"` in [task], one of {} \
                 (a custom plant with {} coordinates has no default)",
                candidates.join(", "),
                candidates.len()
            ),
        )
    };
    let builtin = model.builtin();
    let custom = builtin.is_none();
    let Some(task) = &raw.task else {
        if custom && candidates.len() > 1 {
            return Err(unnamed("task"));
        }
        return Ok(match builtin {
            Some(evompc_model::Builtin::Arm(_)) => TaskSpec::Rectangle,
            _ => {
                let channel = layout.measured().first().copied().unwrap_or(0);
                TaskSpec::Regulate {
                    channel,
                    target: 0.0,
                    wrap: model.is_periodic(channel),
                }
            }
        });
    };
    match task.kind {
        TaskKind::Regulate => {
            let channel = match &task.channel {
                None if custom && candidates.len() > 1 => return Err(unnamed("task.channel")),
                None => layout.measured().first().copied().unwrap_or(0),
                Some(c) => names.iter().position(|n| n == c.get_ref()).ok_or_else(|| {
                    src.at(
                        c,
                        "task.channel",
                        format!("unknown state; use one of {}", names.join(", ")),
                    )
                })?,
            };
            Ok(TaskSpec::Regulate {
                wrap: model.is_periodic(channel),
                channel,
                target: task.target.map(|t| t.0).unwrap_or(0.0),
            })
        }
        TaskKind::Rectangle => Ok(TaskSpec::Rectangle),
    }
}
