def acquire_main():
    print("x")
