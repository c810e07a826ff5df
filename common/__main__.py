"""The plot commands of selmo-mjx runs (`common.plots.main`):

python -m common plot-curves --out fig5.png early=runs/a,runs/b none=runs/c   (paper Fig 5)
python -m common plot-timeline runs/x/timeline.csv --out runs/x/timeline.png (paper Figs 3/4)
"""

from common.plots import main

main()
