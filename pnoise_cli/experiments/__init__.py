"""The thesis' experiments as data (issue 29): each one's grid, budget, reading and claims
(``catalog``), which stored runs it reads at which scale (``runs``), the claims as predicates
with their statistics (``claims``), checked and rendered by `pnoise claims` (``evaluate``,
``render``), and run by `pnoise reproduce`."""
