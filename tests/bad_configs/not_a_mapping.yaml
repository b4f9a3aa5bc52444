# expect: (top level): must be a mapping of sections, got list
- robot
- loop
