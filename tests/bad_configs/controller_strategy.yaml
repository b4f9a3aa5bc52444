# expect: controller.strategy: input should be 'aligned' or 'paper' (got 'fancy')
# expect: controller.tau: input should be greater than 0 (got -5)
controller:
  strategy: fancy
  tau: -5
