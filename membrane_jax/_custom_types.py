"""Type aliases shared by the package (jaxtyping)."""

from jaxtyping import Array, ArrayLike, Bool, Float, Int

Scalar = Float[Array, ""] | float
ScalarLike = Float[ArrayLike, ""]
Vector = Float[Array, " n"]

__all__ = ["Array", "ArrayLike", "Bool", "Float", "Int", "Scalar", "ScalarLike", "Vector"]
