sacx: python3 sacx_mjx.py --task lift_red --aux reach_red move_red --seed 1 --num-seeds 1 --total-env-steps 4000000 --run-root runs/fig5 --checkpoint-every 0 --checkpoint-every-s 0 
