# DDPG (or TD3, SAC: algo=) + HER (+ EBP / PER) on the gymnasium-robotics goal tasks (Zhao & Tresp, CoRL 2018).
# Every value here is the authors' setting (torchrl_ebp SPEC §4) unless its comment says otherwise.
defaults:
  - env: fetch_reach
  - sampler: ebp
  - logger: csv
  - _self_
  - algo: ddpg            # ddpg | td3 | sac; after _self_: a preset may set optim/exploration keys
  - override hydra/job_logging: stdout

seed: 1
device: auto              # auto (CUDA when present) | cpu | cuda | cuda:N: the learner's device
threads: auto             # torch threads of the learner: auto = every core (the workers wait while
                          # it updates); 1 when two runs share a 2-core box
run_dir: runs/${env.name}/${sampler.name}/seed${seed}   # logs, config.yaml, checkpoint
resume: null              # the run_dir of an earlier run: continue it from its checkpoint
compile: false            # true: torch.compile the update rule (loss forward, its backward graph), as
                          # TorchRL's sota-implementations; slower on the 2-core CPU measured
                          # (docs/benchmarks.md, Update speed options), so not the default
compile_mode: default     # torch.compile mode: default | reduce-overhead | max-autotune |
                          # max-autotune-no-cudagraphs
precision: fp32           # fp32 | bf16: the losses' forward under bfloat16 autocast on the learner's
                          # device (parameters, backward and Adam stay float32); not the default

# Schedule: an epoch is `cycles` cycles, then `eval_episodes` deterministic test episodes per
# worker; a cycle is `episodes_per_cycle` whole episodes per worker, `batches` updates, then
# one polyak update of the target networks.
epochs: 50
cycles: 50
episodes_per_cycle: 2
batches: 40
eval_episodes: 10
batch_size: 256
buffer_size: 1000000      # transitions
buffer_device: cpu        # the replay buffer's storage: cpu | auto | cuda | cuda:N; on the
                          # learner's device, batches are drawn and relabeled there (no copy)

collector:
  num_workers: 1          # envs stepping in parallel, one per worker (the authors ran 19)
  backend: local          # local: in-process (1 worker) or MultiSyncCollector processes;
                          # ray: TorchRL's RayCollector actors (pip install -e '.[ray]'), see ray:
  utd_ratio: null         # DDPG updates per env step; null: `batches` per cycle per worker (SPEC §4)
  batch_episodes: true    # true: each worker steps its batch's episodes together (one gymnasium vector
                          # env, one policy call a step for all; the default since 2026-12-23, runs
                          # before it resume with =false); false: one env, episode after episode
  split_cycle: false      # true: episodes_per_cycle, eval_episodes and batches are the cycle's (the
                          # epoch's) totals, split over the workers: the one-worker schedule on
                          # num_workers processes; false: per worker, as the authors' MPI workers
  tensor_policy: true     # true: the policies step as functions of tensors (tensor_policy.py), the
                          # same actions, draws and frames; false: their TensorDictSequentials

ray:                      # collector.backend=ray only; the learner and buffer stay in this process
  address: null           # null: start a local Ray instance; auto: join `ray start --head` of this
                          # machine (or RAY_ADDRESS); host:port: join that head node
  connect_timeout_s: 30   # fail, naming the address, if it does not answer within this time
  cpus_per_worker: 1      # Ray CPUs each training worker reserves (test workers reserve none)
  spread: false           # true: Ray's SPREAD strategy puts the workers on as many nodes as it can

her:
  strategy: future        # future | final | episode | random
  ratio: 0.8              # probability to relabel a sampled transition: k/(k+1), k = 4

network:
  hidden: [256, 256, 256] # ReLU MLPs, actor and critic
  init: xavier            # xavier: Glorot-uniform weights, zero biases (the baselines' TF layers);
                          # default: PyTorch's nn.Linear init (the public PyTorch ports')

optim:
  actor_lr: 1.0e-3
  critic_lr: 1.0e-3
  polyak: 0.95            # target <- polyak * target + (1 - polyak) * online
  action_l2: 1.0          # actor loss += action_l2 * mean((pi / max_u)^2)

exploration:
  noise_eps: 0.2          # Gaussian noise std, times max_u
  random_eps: 0.3         # probability of a uniform random action

eval:                     # the common evaluation set (recipes/evaluation.py); may change on resume
  fixed_seeds: 50         # deterministic episodes from the resets seeded 2e9 + 0 .. 2e9 + N-1: the
                          # same initial states for every arm, seed, algo and the bare loop; 0: off
  every: 5                # epochs: logged as eval/success and eval/success_at_reset

analysis:                 # logging only: may change on resume
  energy_td_every: 0      # every N epochs log analysis/energy_td_r, the Pearson r of trajectory
                          # energy vs mean |TD error| per trajectory (paper Fig. 5); 0 = off
  trajectories: 1000      # trajectories of the buffer it scores

normalizer:               # running mean/std of observations and goals, inside both networks
  clip_obs: 200.0         # inputs clipped to [-clip_obs, clip_obs] first
  clip_range: 5.0         # normalised values clipped to [-clip_range, clip_range]
  eps: 0.01               # lower bound of the std

hydra:
  run:
    dir: .                # outputs go to run_dir, not to a Hydra directory
  output_subdir: null
  job:
    chdir: false
  help:
    app_name: ddpg_her_ebp
    header: |
      DDPG (or TD3, SAC) + HER with Energy-Based Prioritization (EBP), uniform HER or PER on
      the gymnasium-robotics Fetch and ShadowHand tasks.

        python recipes/ddpg_her_ebp.py env=fetch_push sampler=ebp seed=1
        python recipes/ddpg_her_ebp.py env=fetch_push algo=sac sampler=ebp   # algo=ddpg|td3|sac
        python recipes/ddpg_her_ebp.py env=fetch_reach epochs=5 cycles=10 collector.num_workers=2
        python recipes/ddpg_her_ebp.py env=fetch_push collector.backend=ray ray.address=auto \
            collector.num_workers=19
        python recipes/ddpg_her_ebp.py resume=runs/fetch_push/ebp/seed1 epochs=100
        python recipes/plot.py runs/fetch_push/ebp/seed* -o curves.png

      Each env preset carries the env id, T (horizon), gamma = 1 - 1/T, the goal size, the
      reward function and the energy preset (E_max = energy.clip_max). Every key below can be
      overridden with key=value; recipes/config/ has them with comments. Ctrl-C (or SIGTERM)
      stops after the current cycle and checkpoints; resume=RUN_DIR continues exactly.
    footer: |
      Hydra flags (--cfg job, --multirun, ...): python recipes/ddpg_her_ebp.py --hydra-help
    template: |
      ${hydra.help.header}
      == Config groups (pick one with group=option) ==
      $APP_CONFIG_GROUPS
      == Config ==
      $CONFIG
      ${hydra.help.footer}
