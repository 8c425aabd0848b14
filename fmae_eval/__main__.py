from fmae_eval.cli import app

if __name__ == "__main__":  # not when a spawned process imports it as __mp_main__
    app(prog_name="fmae")
