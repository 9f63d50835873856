"""The paper-reproduction study: batched Monte Carlo of the filters over a run axis, the paper's
figures and tables (section 4), campaigns on local processes or a Dask cluster, and the regime map
of where the dynamics-aided filter pays off. Entry point: ``ads study`` (:mod:`ads.commands.study`).
"""
