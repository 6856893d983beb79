//! From what a client sends (text or a raw embedding) to unit query vectors, with the
//! embedding-space guard: text is only compared with features of the tower's own space.

use super::{LabelMatrix, QueryError, SceneIndex, unit_query};
use lesv_models::text::{TextError, TextTower};

#[derive(Clone, Copy, Debug)]
pub enum QueryInput<'a> {
    Text(&'a str),
    Embedding(&'a [f32]),
}

/// Encodes `texts` with `tower` for a query on `index`, after checking that the tower's
/// embedding space and width are the scene's. `(texts.len(), D)` unit rows.
pub fn text_embeddings(
    index: &SceneIndex,
    tower: Option<&TextTower>,
    texts: &[String],
) -> Result<Vec<f32>, QueryError> {
    let tower = tower.ok_or_else(|| {
        QueryError::FailedPrecondition(
            "this server has no text tower loaded (start it with --text-model DIR), so it \
             cannot encode text; send an embedding instead"
                .into(),
        )
    })?;
    let manifest = index.volume().manifest();
    if manifest.embedding_space != tower.embedding_space() {
        return Err(QueryError::FailedPrecondition(format!(
            "scene {} holds features of embedding space {:?}, but the loaded text tower encodes \
             {:?}: query it with an embedding from the matching encoder, or re-fuse it with \
             --embedding-space if its features really are in the tower's space",
            manifest.scene_id,
            manifest.embedding_space,
            tower.embedding_space()
        )));
    }
    if tower.embedding_dim() != index.volume().feature_dim() {
        return Err(QueryError::FailedPrecondition(format!(
            "scene {} has {}-dimensional features but the text tower ({}) makes {}-dimensional \
             embeddings, although both claim space {:?}",
            manifest.scene_id,
            index.volume().feature_dim(),
            tower.dir().display(),
            tower.embedding_dim(),
            manifest.embedding_space
        )));
    }
    tower.encode(texts).map_err(|e| match e {
        TextError::InvalidInput(m) => QueryError::InvalidArgument(m),
        other => QueryError::Internal(other.to_string()),
    })
}

/// One unit query vector for `index`.
pub fn query_embedding(
    index: &SceneIndex,
    tower: Option<&TextTower>,
    input: QueryInput<'_>,
) -> Result<Vec<f32>, QueryError> {
    match input {
        QueryInput::Embedding(e) => unit_query(index, e, "query embedding"),
        QueryInput::Text(t) => {
            if t.trim().is_empty() {
                return Err(QueryError::InvalidArgument(
                    "the query text is empty".into(),
                ));
            }
            text_embeddings(index, tower, &[t.to_string()])
        }
    }
}

/// The negatives of a RELEVANCY query on `index`: `given` (texts or embeddings), or LERF's
/// canonical ones ("object", "things", "stuff", "texture") encoded by the tower.
pub fn relevancy_negatives(
    index: &SceneIndex,
    tower: Option<&TextTower>,
    given: &[QueryInput<'_>],
) -> Result<Vec<Vec<f32>>, QueryError> {
    if given.is_empty() {
        let canonical: Vec<String> = super::DEFAULT_NEGATIVES
            .iter()
            .map(|s| s.to_string())
            .collect();
        let rows = text_embeddings(index, tower, &canonical).map_err(|e| match e {
            QueryError::FailedPrecondition(m) => QueryError::FailedPrecondition(format!(
                "RELEVANCY encodes its default negatives as text, which fails here ({m}); \
                 or pass negatives as embeddings"
            )),
            other => other,
        })?;
        let dim = index.volume().feature_dim();
        return Ok(rows.chunks_exact(dim).map(<[f32]>::to_vec).collect());
    }
    given
        .iter()
        .enumerate()
        .map(|(i, &input)| {
            query_embedding(index, tower, input).map_err(|e| match e {
                QueryError::InvalidArgument(m) => {
                    QueryError::InvalidArgument(format!("negative {i}: {m}"))
                }
                other => other,
            })
        })
        .collect()
}

/// A label matrix from text prompts (encoded by the tower) for point transfer.
pub fn label_matrix(
    index: &SceneIndex,
    tower: Option<&TextTower>,
    prompts: &[String],
) -> Result<LabelMatrix, QueryError> {
    if prompts.is_empty() {
        return Err(QueryError::InvalidArgument(
            "the label list is empty".into(),
        ));
    }
    if let Some(i) = prompts.iter().position(|p| p.trim().is_empty()) {
        return Err(QueryError::InvalidArgument(format!(
            "label prompt {i} is empty"
        )));
    }
    let rows = text_embeddings(index, tower, prompts)?;
    LabelMatrix::new(prompts.len(), index.volume().feature_dim(), rows)
}
