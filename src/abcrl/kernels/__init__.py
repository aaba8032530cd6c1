"""The fast engine (engine = "fast"): counter-based random numbers, polynomial sin and
cos, and each domain's steps as formulas that numba compiles and numpy runs alike.

    jit.py            the numba/numpy switch, compiled lazily
    counter.py        the uniforms: a hash of (row key, step)
    trig.py           sin and cos from + − × alone
    features.py       the ψ sums of the features statistic
    episode.py        the random policy's action, a row's return and steps
    mountain_car.py   the domains' steps and lockstep chunks
    pendulum.py
    engine.py         ticket episodes through them (abcrl.tickets calls it)
"""
