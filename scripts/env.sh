# Environment shared by the demo, the tests and the benchmarks (sourced).
export PROJ_DATA=/usr/share/proj
export QT_QPA_PLATFORM="${QT_QPA_PLATFORM:-offscreen}"
export PYTHONDONTWRITEBYTECODE=1
export MPLBACKEND=Agg
