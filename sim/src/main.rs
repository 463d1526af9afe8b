fn main() {
    println!("teleop-sim: not yet wired");
}
