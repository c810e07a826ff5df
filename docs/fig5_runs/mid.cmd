mid: python3 rhpo_mjx.py --phase mid --bank docs/jaco_bank --seed 1 --num-seeds 1 --total-env-steps 4000000 --run-root runs/fig5 --checkpoint-every 0 --checkpoint-every-s 0 
