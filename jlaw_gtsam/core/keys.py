"""Variable keys: X(t) poses, Z(t) latents, M(k) latent landmarks, all in one gtsam.Values."""

from gtsam import Symbol
from gtsam.symbol_shorthand import M, X, Z

POSE_CHAR = "x"
LATENT_CHAR = "z"
LANDMARK_CHAR = "m"


def key_name(key: int) -> str:
    """Human-readable name of a key, e.g. 'z17', for error messages."""
    sym = Symbol(key)
    return f"{chr(sym.chr())}{sym.index()}"


def key_char(key: int) -> str:
    return chr(Symbol(key).chr())


__all__ = ["X", "Z", "M", "key_name", "key_char", "POSE_CHAR", "LATENT_CHAR", "LANDMARK_CHAR"]
