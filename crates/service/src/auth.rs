//! Bearer tokens: the one check the gRPC gate, the metrics endpoint and the viewer share.

use subtle::ConstantTimeEq;

/// Whether `headers` carry `authorization: Bearer <one of tokens>` (always, when there
/// are no tokens). Constant time in the token compared.
pub fn bearer_matches(tokens: &[Vec<u8>], headers: &http::HeaderMap) -> bool {
    if tokens.is_empty() {
        return true;
    }
    let Some(given) = headers
        .get(http::header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
    else {
        return false;
    };
    token_matches(tokens, given.trim().as_bytes())
}

/// Whether `given` is one of `tokens`, in constant time in the token compared (the
/// viewer's `?token=`, which a page's `<img>` cannot send as a header).
pub fn token_matches(tokens: &[Vec<u8>], given: &[u8]) -> bool {
    let mut ok = subtle::Choice::from(0);
    for token in tokens {
        ok |= token.as_slice().ct_eq(given);
    }
    ok.into()
}
