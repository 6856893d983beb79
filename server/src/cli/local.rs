//! Queries answered from a data directory rather than a server (`lesv edit`, `lesv
//! export`): texts are encoded by the local tower (`--text-model`) or, without one, by the
//! text tower of the server at `--server`, and must land in the scene's embedding space.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use lesv_query::{self as query, QueryInput, SceneIndex, ScoreMode};

use super::query::{QuerySourceArgs, TextModelArgs};

/// A scene of a data directory, and where its texts get encoded.
#[derive(Args)]
pub struct LocalSceneArgs {
    /// Data directory holding the scene (DATA_DIR/scenes/ID); as `serve`, LESV_DATA too.
    #[arg(long, env = "LESV_DATA")]
    pub data: PathBuf,
    #[arg(long)]
    pub scene: String,
    /// Encode texts with this server's text tower (when no --text-model is given).
    #[arg(long, env = "LESV_SERVER")]
    pub server: Option<String>,
    #[command(flatten)]
    pub model: TextModelArgs,
}

impl LocalSceneArgs {
    /// The scene's volume, opened and verified, indexed for queries.
    pub(super) fn open(&self) -> Result<SceneIndex> {
        let scenes = self.data.join("scenes");
        let volume = lesv_volume::Volume::open(&scenes.join(&self.scene))
            .with_context(|| format!("cannot open scene {} in {}", self.scene, scenes.display()))?;
        Ok(SceneIndex::build(volume))
    }

    /// [`text_rows`] with this scene's tower options.
    pub(super) async fn text_rows(&self, texts: &[String], index: &SceneIndex) -> Result<Vec<f32>> {
        text_rows(texts, &self.model, self.server.as_deref(), index).await
    }

    /// [`query_embedding`] with this scene's tower options.
    pub(super) async fn query_embedding(
        &self,
        source: &QuerySourceArgs,
        index: &SceneIndex,
    ) -> Result<Option<Vec<f32>>> {
        query_embedding(source, &self.model, self.server.as_deref(), index).await
    }
}

/// `texts` as a `C x D` row-major matrix in the scene's embedding space.
async fn text_rows(
    texts: &[String],
    model: &TextModelArgs,
    server: Option<&str>,
    index: &SceneIndex,
) -> Result<Vec<f32>> {
    if let Some(tower) = model.load()? {
        return Ok(query::text_embeddings(index, Some(&tower), texts)?);
    }
    let Some(server) = server else {
        bail!("text needs a text tower: --text-model DIR, or --server URL to use the server's");
    };
    let mut client = super::connect(server).await?;
    let answer = client.encode_text(texts).await?;
    let space = &index.volume().manifest().embedding_space;
    if &answer.embedding_space != space {
        bail!(
            "the server's text tower encodes into {:?}, but scene {} was fused in {space:?}",
            answer.embedding_space,
            index.volume().scene_id()
        );
    }
    if answer.embeddings.len() != texts.len() {
        bail!(
            "the server encoded {} of {} texts",
            answer.embeddings.len(),
            texts.len()
        );
    }
    Ok(answer
        .embeddings
        .into_iter()
        .flat_map(|e| e.values)
        .collect())
}

/// The query of `--text` / `--embedding` as a unit embedding of the scene's width, or
/// `None` when neither is given.
async fn query_embedding(
    source: &QuerySourceArgs,
    model: &TextModelArgs,
    server: Option<&str>,
    index: &SceneIndex,
) -> Result<Option<Vec<f32>>> {
    let raw = match source.read()? {
        Some(lesv_client::Query::Embedding(e)) => e,
        Some(lesv_client::Query::Text(text)) => text_rows(&[text], model, server, index).await?,
        None => return Ok(None),
    };
    Ok(Some(query::query_embedding(
        index,
        None,
        QueryInput::Embedding(&raw),
    )?))
}

/// `--mode` of the local verbs.
#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum LocalMode {
    Cosine,
    Normalized,
    Relevancy,
}

impl LocalMode {
    /// The score mode; relevancy's canonical negatives need the local tower.
    pub(super) fn resolve(self, index: &SceneIndex, model: &TextModelArgs) -> Result<ScoreMode> {
        Ok(match self {
            LocalMode::Cosine => ScoreMode::Cosine,
            LocalMode::Normalized => ScoreMode::Normalized,
            LocalMode::Relevancy => {
                let tower = model.load()?;
                ScoreMode::Relevancy {
                    negatives: query::relevancy_negatives(index, tower.as_deref(), &[])?,
                }
            }
        })
    }
}
