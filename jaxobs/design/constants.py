"""Design defaults that the command line needs without importing cvxpy."""

#: Decay rate used when none is given. The paper does not print its sigma; with the paper's
#: bounds and Gamma from the nominal trajectory, Theorem 1 reproduces the paper's regime
#: (sqrt(mu) ~ 1e-5, L0 D = E, gains ~ 1e5) for sigma <= about 0.01 and loses the exact
#: cancellation above (see the report). ``jaxobs design --sigma`` changes it.
DEFAULT_SIGMA = 0.01
