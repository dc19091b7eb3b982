"""membrane_jax: indentation of a neo-Hookean membrane on an incompressible liquid."""
