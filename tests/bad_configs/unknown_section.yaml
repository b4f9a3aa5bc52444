# expect: controler: unknown key; did you mean 'controller'?
controler:
  tau: 10
